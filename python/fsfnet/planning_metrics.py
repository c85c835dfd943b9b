"""Planning metrics: L2 error and collision rate of an ego trajectory, and a baseline.

Trajectories are ``(B, F, 2)`` metres: the ego xy positions at the future frames in the ego
frame of the last history frame (x forward, y left). Grid cell ``(i, j)`` has its centre at
``(x_min + s (i + 0.5), y_min + s (j + 0.5))`` with ``x_min = -X s / 2`` (ego at the centre).

The semantics follow the ST-P3 / UniAD / OccWorld planning metric
(``PlanningMetric.evaluate_coll``):

- at each future step the ego box (1.85 m x 4.084 m, its centre 0.5 m ahead of the
  trajectory point) is placed on the predicted trajectory and tested against that step's
  BEV obstacle map (cells whose centre lies inside the box), the map seen from the same
  frame as the trajectory (:func:`obstacles_in_reference_frame`; ST-P3 warps its future
  labels to the present frame the same way);
- a step at which the box on the *ground-truth* trajectory already collides is not counted
  (the map is wrong there), but the sample stays in the denominator, as in the reference;
- "L2 at 1 s" and "collision at 1 s" average the per-step values over the steps up to 1 s
  (the reference's ``[:cur_time]``); the ``*_at`` variants use that step alone.

The ego box has three forms (``box=``):

- ``"rotated"`` (default): the cells whose centre lies inside the box placed at the exact
  trajectory point and turned to the heading (from the direction of motion); cells off the
  map are not tested.
- ``"axis-aligned"``: the same box, never turned, as the references keep it.
- ``"reference"``: UniAD's rasterisation as well: the cells of the axis-aligned box at the
  origin, each shifted by the trajectory point in cells, the shifted index truncated to a
  whole cell and clipped at the map border (so a box partly off the map tests the border
  cells). It equals ``"axis-aligned"`` where the points lie on the 0.5 m grid and differs by
  up to a cell elsewhere; use it for tables compared with the references' numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from fsfnet.errors import InputError
from fsfnet.labels import FRAME_INTERVAL_S, OBSTACLE_CLASSES, VOXEL_SIZE

EGO_WIDTH_M = 1.85
EGO_LENGTH_M = 4.084
EGO_CENTER_OFFSET_M = 0.5  # box centre ahead of the trajectory point (ST-P3 / UniAD)
MIN_MOTION_M = 0.05  # below this step length the heading is kept from the step before
BOXES = ("rotated", "axis-aligned", "reference")


def to_numpy(value: Any) -> Any:
    """A torch tensor (on any device) as a numpy array; anything else unchanged.

    Checks the type's module, so this file never imports torch itself.
    """
    if type(value).__module__.startswith("torch"):
        return value.detach().cpu().numpy()
    return value


def l2_per_step(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Euclidean distance per sample and step: ``(B, F, 2)`` x 2 -> ``(B, F)``."""
    pred, gt = _check_traj(pred, "pred"), _check_traj(gt, "gt")
    if pred.shape != gt.shape:
        raise InputError(f"pred and gt trajectories differ in shape: {pred.shape} vs {gt.shape}")
    return np.sqrt(((pred - gt) ** 2).sum(axis=-1))


def headings(traj: np.ndarray, initial: float = 0.0) -> np.ndarray:
    """Heading (rad, from +x towards +y) at each point of ``(..., F, 2)`` trajectories.

    The heading at step t is the direction of the motion from step t-1 (the origin before
    step 0); where the ego barely moves the previous heading is kept, starting at
    ``initial`` (0: facing forward in the last history frame).
    """
    traj = np.asarray(to_numpy(traj), dtype=np.float64)
    previous = np.concatenate([np.zeros_like(traj[..., :1, :]), traj[..., :-1, :]], axis=-2)
    delta = traj - previous
    angle = np.arctan2(delta[..., 1], delta[..., 0])
    moving = np.hypot(delta[..., 0], delta[..., 1]) >= MIN_MOTION_M
    out = np.empty(traj.shape[:-1])
    current = np.full(traj.shape[:-2], initial, dtype=np.float64)
    for t in range(traj.shape[-2]):
        current = np.where(moving[..., t], angle[..., t], current)
        out[..., t] = current
    return out


def cell_centers(grid_xy: tuple[int, int], voxel_size: float = VOXEL_SIZE) -> np.ndarray:
    """``(X, Y, 2)`` metric centres of the BEV cells of a grid centred on the ego."""
    nx, ny = grid_xy
    xs = -nx * voxel_size / 2 + voxel_size * (np.arange(nx) + 0.5)
    ys = -ny * voxel_size / 2 + voxel_size * (np.arange(ny) + 0.5)
    return np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)


def box_mask(
    centers: np.ndarray,
    position: np.ndarray,
    heading: np.ndarray,
    length: float = EGO_LENGTH_M,
    width: float = EGO_WIDTH_M,
    forward_offset: float = 0.0,
) -> np.ndarray:
    """Cells inside boxes: ``centers (X, Y, 2)``, ``position (..., 2)``, ``heading (...)``.

    The box is ``length`` along the heading and ``width`` across, its centre
    ``forward_offset`` ahead of ``position``. Returns bool ``(..., X, Y)``.
    """
    position = np.asarray(to_numpy(position), dtype=np.float64)
    heading = np.asarray(to_numpy(heading), dtype=np.float64)
    cos, sin = np.cos(heading)[..., None, None], np.sin(heading)[..., None, None]
    dx = centers[..., 0] - position[..., 0, None, None]  # (..., X, Y)
    dy = centers[..., 1] - position[..., 1, None, None]
    along = dx * cos + dy * sin - forward_offset
    across = -dx * sin + dy * cos
    return (np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)


def obstacle_map(volume: np.ndarray, classes: tuple[int, ...] = OBSTACLE_CLASSES) -> np.ndarray:
    """BEV obstacle map: a column is an obstacle if any voxel has one of ``classes``.

    ``(..., X, Y, Z)`` uint8 -> bool ``(..., X, Y)``.
    """
    lookup = np.zeros(256, dtype=bool)
    lookup[list(classes)] = True
    return lookup[np.asarray(to_numpy(volume))].any(axis=-1)


def obstacles_in_reference_frame(
    obstacles: np.ndarray, poses: np.ndarray, voxel_size: float = VOXEL_SIZE
) -> np.ndarray:
    """Future obstacle maps, each in its own frame's ego coordinates (as Occ3D stores them),
    seen from the reference frame the trajectories live in (nearest cell; cells coming
    from outside a map are free).

    ``obstacles`` bool ``(B, F, X, Y)``; ``poses`` ``(B, T, 4, 4)`` ego-to-global of the
    whole window, whose last ``F`` are the future frames and the one before them the
    reference. Returns bool ``(B, F, X, Y)``.
    """
    from fsfnet import bevflow
    from fsfnet.geometry import homography_from_motion, relative_motion

    obstacles = np.asarray(to_numpy(obstacles), dtype=bool)
    poses = np.asarray(to_numpy(poses), dtype=np.float64)
    b, f, x, y = obstacles.shape if obstacles.ndim == 4 else (0, 0, 0, 0)
    if obstacles.ndim != 4 or poses.ndim != 4 or poses.shape[0] != b or poses.shape[1] <= f:
        raise InputError(
            f"obstacles (B, F, X, Y) and poses (B, T > F, 4, 4) must agree, got "
            f"{obstacles.shape} and {poses.shape}"
        )
    free = bevflow.FREE
    # (B, F, X, Y, 1) labels: 0 an obstacle, free elsewhere, so that bevflow.warp moves them
    labels = np.where(obstacles, 0, free).astype(np.uint8)[..., None]
    out = np.empty_like(obstacles)
    reference = poses[:, -f - 1]
    for i in range(b):
        for t in range(f):
            to_reference = relative_motion(poses[i, t - f], reference[i])  # frame t -> ref
            h = homography_from_motion(to_reference, (x, y), voxel_size)
            out[i, t] = bevflow.warp(labels[i, t], h)[..., 0] != free
    return out


def boxes_map(
    boxes: np.ndarray, grid_xy: tuple[int, int], voxel_size: float = VOXEL_SIZE
) -> np.ndarray:
    """Rasterise agent boxes ``(..., N, 5)`` = ``(x, y, yaw, length, width)`` into BEV.

    Rows with a NaN are padding. Returns bool ``(..., X, Y)``.
    """
    boxes = np.asarray(to_numpy(boxes), dtype=np.float64)
    if boxes.ndim < 2 or boxes.shape[-1] != 5:
        raise InputError(f"boxes must be (..., N, 5) x, y, yaw, length, width; got {boxes.shape}")
    centers = cell_centers(grid_xy, voxel_size)
    out = np.zeros((*boxes.shape[:-2], *grid_xy), dtype=bool)
    for index in np.ndindex(*boxes.shape[:-2]):
        for x, y, yaw, length, width in boxes[index]:
            if np.isnan([x, y, yaw, length, width]).any():
                continue
            out[index] |= box_mask(centers, np.array([x, y]), np.array(yaw), length, width)
    return out


def ego_collisions(
    traj: np.ndarray,
    obstacles: np.ndarray,
    voxel_size: float = VOXEL_SIZE,
    box: str = "rotated",
) -> np.ndarray:
    """Whether the ego box on ``traj (B, F, 2)`` hits ``obstacles (B, F, X, Y)``: ``(B, F)``.

    ``box`` is one of :data:`BOXES` (see the module doc)."""
    _check_box(box)
    traj = _check_traj(traj, "traj")
    obstacles = np.asarray(to_numpy(obstacles), dtype=bool)
    if obstacles.ndim != 4 or obstacles.shape[:2] != traj.shape[:2]:
        raise InputError(
            f"obstacles must be (B, F, X, Y) matching traj {traj.shape[:2]}, got {obstacles.shape}"
        )
    if box == "reference":
        return _reference_collisions(traj, obstacles, voxel_size)
    centers = cell_centers(obstacles.shape[2:], voxel_size)
    heading = headings(traj) if box == "rotated" else np.zeros(traj.shape[:2])
    inside = box_mask(centers, traj, heading, forward_offset=EGO_CENTER_OFFSET_M)
    return (inside & obstacles).any(axis=(-2, -1))


def _reference_collisions(traj: np.ndarray, obstacles: np.ndarray, voxel_size: float) -> np.ndarray:
    """UniAD's test: the box cells at the origin shifted by ``traj / voxel_size`` cells,
    truncated and clipped to the map. ``(B, F)``."""
    grid = obstacles.shape[2:]
    centers = cell_centers(grid, voxel_size)
    at_origin = box_mask(centers, np.zeros(2), np.zeros(()), forward_offset=EGO_CENTER_OFFSET_M)
    cells = np.argwhere(at_origin).astype(np.float64)  # (K, 2) cell indices
    shifted = cells[None, None] + traj[:, :, None, :] / voxel_size  # (B, F, K, 2)
    index = np.floor(shifted).astype(np.int64)  # indices are >= 0 on the map: trunc = floor
    ix = np.clip(index[..., 0], 0, grid[0] - 1)
    iy = np.clip(index[..., 1], 0, grid[1] - 1)
    b, f = np.meshgrid(np.arange(traj.shape[0]), np.arange(traj.shape[1]), indexing="ij")
    return np.asarray(obstacles[b[..., None], f[..., None], ix, iy].any(axis=-1))


def constant_velocity(history_traj: np.ndarray, steps: int) -> np.ndarray:
    """Planning baseline: keep the last history step's displacement.

    ``history_traj (B, H, 2)`` (last row the origin) -> ``(B, steps, 2)``.
    """
    history = _check_traj(history_traj, "history_traj")
    if history.shape[1] < 2:
        return np.zeros((history.shape[0], steps, 2), dtype=np.float32)
    velocity = history[:, -1] - history[:, -2]  # metres per frame
    k = np.arange(1, steps + 1, dtype=np.float64)[None, :, None]
    return (history[:, -1:] + k * velocity[:, None]).astype(np.float32)


def constant_acceleration(history_traj: np.ndarray, steps: int) -> np.ndarray:
    """Planning baseline: keep the last step's change of displacement as well.

    Step ``k`` lies at ``p + k v + a k (k + 1) / 2`` with ``v`` the last displacement and
    ``a`` its change from the one before; constant velocity with fewer than 3 positions.
    """
    history = _check_traj(history_traj, "history_traj")
    if history.shape[1] < 3:
        return constant_velocity(history, steps)
    velocity = history[:, -1] - history[:, -2]
    acceleration = velocity - (history[:, -2] - history[:, -3])
    k = np.arange(1, steps + 1, dtype=np.float64)[None, :, None]
    moved = k * velocity[:, None] + 0.5 * k * (k + 1) * acceleration[:, None]
    return (history[:, -1:] + moved).astype(np.float32)


@dataclass
class PlanningReport:
    """Planning scores; keys like ``"1s"`` (where the horizon reaches) and ``"avg"``.

    ``l2`` and ``collision`` average over the steps up to each time, ``l2_at`` and
    ``collision_at`` take that step alone; L2 in metres, collision rate in percent.
    """

    samples: int
    l2: dict[str, float]
    l2_at: dict[str, float]
    collision: dict[str, float]
    collision_at: dict[str, float]
    excluded_steps: list[int]

    def to_dict(self) -> dict[str, Any]:
        return {
            "samples": self.samples,
            "l2": self.l2,
            "l2_at": self.l2_at,
            "collision": self.collision,
            "collision_at": self.collision_at,
            "excluded_steps": self.excluded_steps,
        }


class PlanningMetrics:
    """Streaming accumulator of L2 and collision rate over a split."""

    def __init__(
        self,
        steps: int,
        frame_interval_s: float = FRAME_INTERVAL_S,
        voxel_size: float = VOXEL_SIZE,
        box: str = "rotated",
    ) -> None:
        if not isinstance(steps, int) or steps < 1:
            raise InputError(f"steps must be a positive int, got {steps!r}")
        _check_box(box)
        self.steps = steps
        self.frame_interval_s = frame_interval_s
        self.voxel_size = voxel_size
        self.box = box
        self.l2_sum = np.zeros(steps)
        self.collision_sum = np.zeros(steps)
        self.excluded = np.zeros(steps, dtype=np.int64)
        self.samples = 0
        self.collision_samples = 0  # samples that came with obstacle maps

    def update(self, pred: np.ndarray, gt: np.ndarray, obstacles: np.ndarray | None) -> None:
        """Add a batch: trajectories ``(B, F, 2)``, obstacle maps bool ``(B, F, X, Y)``.

        Without obstacle maps only L2 is accumulated; collision is the rate over the samples
        that had them (NaN, not measured, when none had).
        """
        distances = l2_per_step(pred, gt)
        if distances.shape[1] != self.steps:
            raise InputError(f"expected {self.steps} trajectory steps, got {distances.shape[1]}")
        self.l2_sum += distances.sum(axis=0)
        if obstacles is not None:
            gt_hits = ego_collisions(gt, obstacles, self.voxel_size, self.box)
            hits = ego_collisions(pred, obstacles, self.voxel_size, self.box)
            self.collision_sum += (hits & ~gt_hits).sum(axis=0)
            self.excluded += gt_hits.sum(axis=0)
            self.collision_samples += distances.shape[0]
        self.samples += distances.shape[0]

    def compute(self) -> PlanningReport:
        """Means over the samples seen so far."""
        n = max(self.samples, 1)
        l2_step = self.l2_sum / n
        measured = self.collision_samples or np.nan
        col_step = 100.0 * self.collision_sum / measured
        cumulative = np.arange(1, self.steps + 1)
        return PlanningReport(
            samples=self.samples,
            l2=self._by_time(np.cumsum(l2_step) / cumulative),
            l2_at=self._by_time(l2_step),
            collision=self._by_time(np.cumsum(col_step) / cumulative),
            collision_at=self._by_time(col_step),
            excluded_steps=self.excluded.tolist(),
        )

    def _by_time(self, values: np.ndarray) -> dict[str, float]:
        """Every step by its time (``"0.5s"``, ``"1s"``...) and ``"avg"`` of 1 s / 2 s / 3 s."""
        out = {f"{(t + 1) * self.frame_interval_s:g}s": float(v) for t, v in enumerate(values)}
        whole = [out[k] for k in ("1s", "2s", "3s") if k in out]
        out["avg"] = float(np.mean(whole)) if whole else float(np.mean(values))
        return out


def _check_box(box: str) -> None:
    if box not in BOXES:
        raise InputError(f"box must be one of {BOXES}, got {box!r}")


def _check_traj(value: Any, name: str) -> np.ndarray:
    array = np.asarray(to_numpy(value), dtype=np.float64)
    if array.ndim != 3 or array.shape[-1] != 2:
        raise InputError(f"{name} must be a (B, F, 2) trajectory in metres, got {array.shape}")
    if not np.isfinite(array).all():
        raise InputError(f"{name} contains NaN or inf")
    return array
