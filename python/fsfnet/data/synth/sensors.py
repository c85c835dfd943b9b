"""Visibility masks by ray casting from the ego: ``mask_lidar`` and ``mask_camera``.

The rays are cast in polar form over the frame's height map: along each azimuth the
horizon (the highest elevation angle of the column tops met so far) is a running maximum,
and a voxel is visible when part of it rises above the horizon of the columns in front of
it. The camera sees every voxel in its vertical field of view; the lidar only voxels that
one of its beams (32 elevations, as nuScenes' HDL-32E) passes through.
"""

from __future__ import annotations

import numpy as np

from fsfnet.labels import FREE, RANGE_MIN, VOXEL_SIZE

LIDAR_BEAMS_DEG = np.linspace(-30.67, 10.67, 32)


class Sensors:
    """Ray casting set up once for a grid ``(X, Y, Z)``; :meth:`masks` runs per frame."""

    def __init__(
        self,
        grid: tuple[int, int, int],
        lidar_height: float = 1.84,
        camera_height: float = 1.6,
        camera_fov_deg: tuple[float, float] = (-19.6, 19.6),
    ) -> None:
        size_x, size_y, size_z = grid
        self.grid = grid
        self.lidar_height, self.camera_height = lidar_height, camera_height
        x = -size_x * VOXEL_SIZE / 2 + VOXEL_SIZE * (np.arange(size_x) + 0.5)
        y = -size_y * VOXEL_SIZE / 2 + VOXEL_SIZE * (np.arange(size_y) + 0.5)
        self.z_bottom = RANGE_MIN[2] + VOXEL_SIZE * np.arange(size_z)  # (Z,)
        r = np.hypot(x[:, None], y[None, :])  # (X, Y)
        theta = np.arctan2(y[None, :], x[:, None])
        # polar samples: azimuth bins fine enough for a voxel at the far corner
        r_max = float(r.max()) + VOXEL_SIZE
        self.n_az = int(2 ** np.ceil(np.log2(2 * np.pi * r_max / VOXEL_SIZE)))
        radii = np.arange(VOXEL_SIZE / 2, r_max, VOXEL_SIZE).astype(np.float32)  # (R,)
        az = 2 * np.pi * (np.arange(self.n_az) + 0.5) / self.n_az - np.pi
        px = radii[None, :] * np.cos(az[:, None])  # (A, R)
        py = radii[None, :] * np.sin(az[:, None])
        pi = np.floor(px / VOXEL_SIZE + size_x / 2).astype(np.int64)
        pj = np.floor(py / VOXEL_SIZE + size_y / 2).astype(np.int64)
        self.sample_valid = (pi >= 0) & (pi < size_x) & (pj >= 0) & (pj < size_y)
        self.sample_index = np.clip(pi, 0, size_x - 1) * size_y + np.clip(pj, 0, size_y - 1)
        self.radii = radii
        # each column reads the horizon of the samples clearly in front of it (not itself)
        self.col_az = np.clip(
            ((theta + np.pi) / (2 * np.pi) * self.n_az).astype(np.int64), 0, self.n_az - 1
        )
        self.col_r = np.searchsorted(radii, r - 0.6) - 1  # -1: nothing in front
        self.r = r
        # the neighbour one voxel closer to the sensor: along the dominant axis, and in z
        step_x = np.where(np.abs(x[:, None]) >= np.abs(y[None, :]), -np.sign(x[:, None]), 0)
        step_y = np.where(np.abs(x[:, None]) < np.abs(y[None, :]), -np.sign(y[None, :]), 0)
        self.toward_i = np.clip(np.arange(size_x)[:, None] + step_x, 0, size_x - 1).astype(np.int64)
        self.toward_j = np.clip(np.arange(size_y)[None, :] + step_y, 0, size_y - 1).astype(np.int64)
        centre_z = self.z_bottom + VOXEL_SIZE / 2
        self.toward_k = np.clip(
            np.arange(size_z) + np.where(centre_z < camera_height, 1, -1), 0, size_z - 1
        )
        z_top = self.z_bottom + VOXEL_SIZE
        cam_top = np.arctan2(z_top[None, None, :] - camera_height, r[..., None])  # (X, Y, Z)
        cam_bottom = np.arctan2(self.z_bottom[None, None, :] - camera_height, r[..., None])
        lo, hi = np.deg2rad(camera_fov_deg[0]), np.deg2rad(camera_fov_deg[1])
        self.camera_top = cam_top.astype(np.float32)
        self.camera_fov = (cam_top > lo) & (cam_bottom < hi)
        # the highest lidar beam through each voxel, or -inf when none passes through it
        lid_top = np.arctan2(z_top[None, None, :] - lidar_height, r[..., None])
        lid_bottom = np.arctan2(self.z_bottom[None, None, :] - lidar_height, r[..., None])
        beams = np.deg2rad(LIDAR_BEAMS_DEG)
        highest = np.searchsorted(beams, lid_top, side="right") - 1
        best = beams[np.clip(highest, 0, len(beams) - 1)]
        self.lidar_beam = np.where((highest >= 0) & (best >= lid_bottom), best, -np.inf).astype(
            np.float32
        )

    def _horizon(self, top_z: np.ndarray, height: float) -> np.ndarray:
        """(X, Y) elevation angle of the horizon in front of each column, seen from ``height``."""
        tops = top_z.reshape(-1)[self.sample_index]  # (A, R)
        elevation = np.where(
            self.sample_valid, np.arctan2(tops - height, self.radii[None, :]), -np.inf
        )
        horizon = np.maximum.accumulate(elevation, axis=1)
        out = horizon[self.col_az, np.maximum(self.col_r, 0)]
        return np.where(self.col_r >= 0, out, -np.inf).astype(np.float32)

    def top_heights(self, frame: np.ndarray) -> np.ndarray:
        """(X, Y) height in metres of the top of each column's highest occupied voxel."""
        occupied = frame != FREE
        size_z = frame.shape[2]
        top = size_z - 1 - np.argmax(occupied[..., ::-1], axis=2)
        heights = RANGE_MIN[2] + VOXEL_SIZE * (top + 1)
        return np.where(occupied.any(axis=2), heights, -np.inf)

    def masks(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(mask_lidar, mask_camera)`` bool ``(X, Y, Z)`` of a frame ``(X, Y, Z)`` uint8."""
        top_z = self.top_heights(frame)
        exposed = self._exposed(frame != FREE)
        lidar = exposed & (self.lidar_beam >= self._horizon(top_z, self.lidar_height)[..., None])
        camera_horizon = self._horizon(top_z, self.camera_height)[..., None]
        camera = exposed & self.camera_fov & (self.camera_top > camera_horizon)
        return lidar, camera

    def _exposed(self, occupied: np.ndarray) -> np.ndarray:
        """Voxels whose neighbours towards the sensor (sideways and in z) are not both occupied."""
        side = occupied[self.toward_i, self.toward_j]  # (X, Y, Z)
        vertical = occupied[:, :, self.toward_k]
        return ~(side & vertical)

    def line_of_sight(self, frame: np.ndarray, height: float) -> np.ndarray:
        """(X, Y, Z) bool: voxels a sensor at ``height`` m above the grid centre can see."""
        top_z = self.top_heights(frame)
        horizon = self._horizon(top_z, height)[..., None]
        z_top = self.z_bottom + VOXEL_SIZE
        elevation = np.arctan2(z_top[None, None, :] - height, self.r[..., None])
        return self._exposed(frame != FREE) & (elevation > horizon)

    def seen_columns(self, frame: np.ndarray) -> np.ndarray:
        """(X, Y) bool: columns whose highest occupied voxel is in line of sight."""
        top_z = self.top_heights(frame)
        horizon = self._horizon(top_z, self.camera_height)
        return np.isfinite(top_z) & (np.arctan2(top_z - self.camera_height, self.r) > horizon)
