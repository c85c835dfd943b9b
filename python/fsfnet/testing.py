"""Scenes of known motion for the tests and benchmarks of the BEV-flow engine.

A *box world*: flat ground (label 11, driveable surface) and random oriented boxes, some of
them cars driving straight at a constant speed, seen by an ego vehicle that drives at a
constant speed and turn rate, one frame every :data:`~fsfnet.labels.FRAME_INTERVAL_S`. Every
frame is rendered from the ego pose of its time, so the true grid homography between
consecutive frames is known exactly: :func:`drive` returns both.

Like :mod:`numpy.testing`, this module serves the tests (``tests/test_bevflow.py``) and the
benchmarks (``benchmarks/bench_bevflow.py``), not the model; a seed always gives the same
scene. :data:`BOX_WORLD` (static boxes) is the tests' world, :data:`TRAFFIC` (fewer static
boxes, moving cars) the benchmark's.

    from fsfnet.testing import TRAFFIC, drive

    frames, truth = drive(seed, frames=4, world=TRAFFIC)  # (T, X, Y, Z) and (T - 1, 3, 3)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fsfnet.geometry import homography_from_motion, yaw_pose
from fsfnet.labels import FRAME_INTERVAL_S, FREE, GRID_SHAPE, VOXEL_SIZE

__all__ = ["BOX_WORLD", "TRAFFIC", "World", "drive", "random_boxes", "render"]

GROUND = 11  # driveable surface
CAR = 4


@dataclass(frozen=True)
class World:
    """What a drive passes through and how the ego drives; lengths in metres, ranges
    ``(low, high)`` of uniform draws."""

    boxes: int = 60
    """Static boxes."""
    area: float | None = None
    """Half the side of the square holding the box centres, about the first ego pose
    (None: the grid's extent along x, ``X * voxel_size``)."""
    min_half_size: tuple[float, float] = (0.8, 0.8)
    """Least half length and half width of a box."""
    max_half_size: tuple[float, float] = (6.0, 4.0)
    labels: tuple[int, ...] = (1, 4, 10, 15, 16)
    """Classes of the boxes (each box 2 to Z - 1 levels tall)."""
    cars: int = 0
    """Cars (label 4, 4 levels tall) drawn after the static boxes, driving straight ahead."""
    car_min_half_size: tuple[float, float] = (2.0, 0.9)
    car_max_half_size: tuple[float, float] = (2.5, 1.1)
    car_speed: tuple[float, float] = (0.0, 10.0)
    """Speed of each car, m/s."""
    ego_speed: tuple[float, float] = (3.0, 12.0)
    """Speed of the ego, m/s."""
    yaw_rate: float = 0.3
    """The ego turns at a rate drawn from ``(-yaw_rate, yaw_rate)``, rad/s."""


BOX_WORLD = World()
"""Sixty static boxes of five classes over the grid's extent; the tests' world."""

TRAFFIC = World(
    boxes=45,
    area=90.0,
    min_half_size=(1.0, 1.0),
    max_half_size=(8.0, 5.0),
    labels=(1, 15, 16),
    cars=12,
    ego_speed=(2.0, 12.0),
    yaw_rate=0.35,
)
"""Forty-five static boxes and twelve moving cars over 180 m; the benchmark's world."""


def random_boxes(
    rng: np.random.Generator,
    n: int,
    x_range: tuple[float, float],
    y_extent: float,
    max_half_size: tuple[float, float],
    levels: int,
    labels: tuple[int, ...] = BOX_WORLD.labels,
    min_half_size: tuple[float, float] = BOX_WORLD.min_half_size,
) -> np.ndarray:
    """``n`` still boxes ``(cx, cy, half_length, half_width, yaw, top, label, speed)``,
    ``(n, 8)``, for :func:`render`: centres in ``x_range`` by ``+-y_extent`` metres, half
    length and half width from ``min_half_size`` to ``max_half_size``, tops 2 to
    ``levels - 1``, classes from ``labels``."""
    return np.stack(
        [
            rng.uniform(*x_range, n),
            rng.uniform(-y_extent, y_extent, n),
            rng.uniform(min_half_size[0], max_half_size[0], n),
            rng.uniform(min_half_size[1], max_half_size[1], n),
            rng.uniform(-np.pi, np.pi, n),
            rng.integers(2, levels, n),
            rng.choice(labels, n),
            np.zeros(n),
        ],
        axis=1,
    )


def render(
    boxes: np.ndarray,
    pose: np.ndarray,
    shape: tuple[int, int, int],
    t: float = 0.0,
    voxel_size: float = VOXEL_SIZE,
) -> np.ndarray:
    """The uint8 labels ``shape`` seen from the 4x4 ego pose ``pose`` at time ``t`` (s):
    ground at level 0, each box of :func:`random_boxes` filling levels 1 to ``top - 1`` of
    the cells it covers (the highest box wins), moved ``t * speed`` along its heading (a
    box without the speed column stands still)."""
    rows, cols, levels = shape
    xs = -rows * voxel_size / 2 + voxel_size * (np.arange(rows) + 0.5)
    ys = -cols * voxel_size / 2 + voxel_size * (np.arange(cols) + 0.5)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    world = (pose @ np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size), np.ones(gx.size)]))[:2]
    height = np.ones(rows * cols, np.int64)
    label = np.full(rows * cols, GROUND, np.int64)
    speed = boxes[:, 7] if boxes.shape[1] > 7 else np.zeros(len(boxes))
    centre_x = boxes[:, 0] + t * speed * np.cos(boxes[:, 4])
    centre_y = boxes[:, 1] + t * speed * np.sin(boxes[:, 4])
    for cx, cy, box in zip(centre_x, centre_y, boxes, strict=True):
        half_length, half_width, yaw, top, cls = box[2:7]
        c, s = np.cos(yaw), np.sin(yaw)
        dx, dy = world[0] - cx, world[1] - cy
        inside = (np.abs(c * dx + s * dy) < half_length) & (np.abs(-s * dx + c * dy) < half_width)
        higher = inside & (top > height)
        height[higher], label[higher] = int(top), int(cls)
    vol = np.full((rows * cols, levels), FREE, np.uint8)
    vol[:, 0] = GROUND
    z = np.arange(levels)[None, :]
    filled = (z >= 1) & (z < height[:, None])
    vol[filled] = np.broadcast_to(label[:, None], filled.shape)[filled]
    return vol.reshape(rows, cols, levels)


def drive(
    seed: np.random.Generator | int,
    frames: int,
    shape: tuple[int, int, int] = GRID_SHAPE,
    world: World = BOX_WORLD,
    voxel_size: float = VOXEL_SIZE,
) -> tuple[np.ndarray, np.ndarray]:
    """A drive through a random ``world``: the uint8 frames ``(frames, X, Y, Z)`` and the
    true grid homographies ``(frames - 1, 3, 3)`` between consecutive ones (frame t to
    t + 1, in :func:`fsfnet.bevflow.estimate_homography`'s convention).

    ``seed``: a seed, or a generator (drawn from, so that consecutive drives differ), as
    :func:`numpy.random.default_rng` takes it.
    """
    rng = np.random.default_rng(seed)
    area = shape[0] * voxel_size if world.area is None else world.area
    levels = shape[2]
    boxes = random_boxes(
        rng,
        world.boxes,
        (-area, area),
        area,
        world.max_half_size,
        levels,
        world.labels,
        world.min_half_size,
    )
    if world.cars:
        cars = random_boxes(
            rng,
            world.cars,
            (-area, area),
            area,
            world.car_max_half_size,
            levels,
            world.labels,
            world.car_min_half_size,
        )
        cars[:, 5], cars[:, 6] = 4, CAR
        cars[:, 7] = rng.uniform(*world.car_speed, world.cars)
        boxes = np.concatenate([boxes, cars])
    speed = rng.uniform(*world.ego_speed)
    yaw_rate = rng.uniform(-world.yaw_rate, world.yaw_rate)
    dt = FRAME_INTERVAL_S
    poses, x, y, yaw = [], 0.0, 0.0, 0.0
    for _ in range(frames):
        poses.append(yaw_pose(x, y, yaw))
        yaw += dt * yaw_rate
        x, y = x + dt * speed * np.cos(yaw), y + dt * speed * np.sin(yaw)
    e = np.stack(poses)
    rel = np.linalg.inv(e[1:]) @ e[:-1]
    truth = np.array([homography_from_motion(r, shape, voxel_size) for r in rel], np.float64)
    views = np.stack([render(boxes, p, shape, dt * t, voxel_size) for t, p in enumerate(e)])
    return views, truth.reshape(-1, 3, 3)
