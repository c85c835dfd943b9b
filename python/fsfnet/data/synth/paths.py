"""Polylines parameterised by arc length: lanes, sidewalks and the ego route."""

from __future__ import annotations

import numpy as np


class Path:
    """A 2D polyline with cumulative arc length; ``at(s)`` gives positions and headings."""

    def __init__(self, points: np.ndarray) -> None:
        points = np.asarray(points, dtype=np.float64)
        step = np.linalg.norm(np.diff(points, axis=0), axis=1)
        keep = np.concatenate([[True], step > 1e-6])  # drop repeated points
        self.points = points[keep]  # (N, 2)
        self.s = np.concatenate(
            [[0.0], np.cumsum(np.linalg.norm(np.diff(self.points, axis=0), axis=1))]
        )
        tangent = np.gradient(self.points, axis=0)
        self.yaw = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Positions (..., 2) and headings (...) at arc lengths ``s`` (clamped to the ends)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        x = np.interp(s, self.s, self.points[:, 0])
        y = np.interp(s, self.s, self.points[:, 1])
        return np.stack([x, y], axis=-1), np.interp(s, self.s, self.yaw)

    def curvature(self, s: np.ndarray) -> np.ndarray:
        """Absolute curvature |d yaw / d s| at ``s`` (from a 4 m central difference)."""
        _, ahead = self.at(np.asarray(s) + 2.0)
        _, behind = self.at(np.asarray(s) - 2.0)
        return np.abs(ahead - behind) / 4.0

    def reversed(self) -> Path:
        return Path(self.points[::-1])

    def offset(self, distance: float) -> Path:
        """The parallel polyline ``distance`` metres to the left (negative: right)."""
        normal = np.stack([-np.sin(self.yaw), np.cos(self.yaw)], axis=1)
        return Path(self.points + distance * normal)
