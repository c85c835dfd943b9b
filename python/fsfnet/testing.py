"""Scenes of known motion for the tests and benchmarks of the BEV-flow engine.

A *box world*: flat ground (label 11, driveable surface) and random oriented boxes, some of
them cars driving straight at a constant speed, seen by an ego vehicle that drives at a
constant speed and turn rate, one frame every :data:`~fsfnet.labels.FRAME_INTERVAL_S`. Every
frame is rendered from the ego pose of its time, so the true grid homography between
consecutive frames is known exactly: :func:`drive` returns both.

A *street world* (:func:`street_sequences`), built by hand unlike the synthetic generator,
for the per-object motion and the unseen-world benchmarks.

Like :mod:`numpy.testing`, this module serves the tests (``tests/test_bevflow.py``) and the
benchmarks (``benchmarks/bench_bevflow.py``, ``bench_instances.py``, ``bench_unseen.py``),
not the model; a seed always gives the same scene. :data:`BOX_WORLD` (static boxes) is the
tests' world, :data:`TRAFFIC` (fewer static boxes, moving cars) the benchmark's.

    from fsfnet.testing import TRAFFIC, drive

    frames, truth = drive(seed, frames=4, world=TRAFFIC)  # (T, X, Y, Z) and (T - 1, 3, 3)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fsfnet.geometry import homography_from_motion, yaw_pose
from fsfnet.labels import FRAME_INTERVAL_S, FREE, GRID_SHAPE, VOXEL_SIZE

__all__ = ["BOX_WORLD", "TRAFFIC", "World", "drive", "random_boxes", "render", "street_sequences"]

GROUND = 11  # driveable surface
CAR = 4
ROAD, SIDEWALK, BUILDING, PEDESTRIAN, TRUCK = 11, 13, 15, 7, 10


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


def _street_box(
    vol: np.ndarray,
    centre: np.ndarray,
    size: tuple[float, float],
    yaw: float,
    label: int,
    height: int,
) -> None:
    """Rasterise a box (metres, ego frame of this frame) into ``vol`` (levels 1..height)."""
    x, y = vol.shape[:2]
    half = max(size) / 2 + 1
    lo = ((centre - half) / VOXEL_SIZE + np.array([x, y]) / 2).astype(int)
    hi = ((centre + half) / VOXEL_SIZE + np.array([x, y]) / 2).astype(int) + 1
    lo, hi = np.clip(lo, 0, [x, y]), np.clip(hi, 0, [x, y])
    if (hi <= lo).any():
        return
    i, j = np.mgrid[lo[0] : hi[0], lo[1] : hi[1]]
    px = (i + 0.5 - x / 2) * VOXEL_SIZE - centre[0]
    py = (j + 0.5 - y / 2) * VOXEL_SIZE - centre[1]
    c, s = np.cos(yaw), np.sin(yaw)
    inside = (np.abs(c * px + s * py) <= size[0] / 2) & (np.abs(-s * px + c * py) <= size[1] / 2)
    vol[i[inside], j[inside], 1 : 1 + height] = label


def street_sequences(
    grid: tuple[int, int, int], frames: int, seed: int
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Every (4-frame history, 4-frame future) of a street world built by hand, unlike the
    synthetic generator: a straight road and a crossing street between sidewalks and
    buildings, the ego driving at 5 m/s, cars at 2 to 16 m/s, a car turning at a constant
    rate, crossing traffic, pedestrians crossing, a platoon of cars bumper to bumper and a van
    parked against a building; no label noise. ``frames`` frames, uint8 ``(4, X, Y, Z)``
    each."""
    rng = np.random.default_rng(seed)
    x, y, _ = grid
    span = x * VOXEL_SIZE / 2
    ego_speed, dt = 5.0, 0.5
    # agents: (label, start xy in world metres, velocity xy m/s, yaw rate rad/s, size)
    agents: list[tuple[int, list[float], list[float], float, tuple[float, float]]] = []
    for k in range(6):  # traffic along the road, both directions, 2..16 m/s
        direction = 1 if k % 2 == 0 else -1
        start = [rng.uniform(-span, span), -1.8 * direction]
        velocity = [direction * rng.uniform(2, 16), 0.0]
        agents.append((CAR, start, velocity, 0.0, (4.4, 1.9)))
    for k in range(3):  # crossing traffic on the side street
        start = [12.0 + 3.0 * k, rng.uniform(-span, span)]
        velocity = [0.0, rng.choice([-1, 1]) * rng.uniform(4, 10)]
        agents.append((CAR, start, velocity, 0.0, (1.9, 4.4)))
    agents.append((CAR, [-6.0, 6.0], [6.0, 0.0], 0.6, (4.4, 1.9)))  # turning into the side street
    for _ in range(4):  # pedestrians crossing the road
        start = [rng.uniform(-span, span), rng.choice([-7.0, 7.0])]
        velocity = [0.0, rng.choice([-1, 1]) * rng.uniform(0.8, 1.8)]
        agents.append((PEDESTRIAN, start, velocity, 0.0, (0.6, 0.6)))
    platoon_x = rng.uniform(-span, 0)
    for k in range(3):  # a platoon bumper to bumper (touching), 8 m/s
        agents.append((CAR, [platoon_x + 4.5 * k, 1.8], [8.0, 0.0], 0.0, (4.5, 1.9)))
    agents.append((TRUCK, [-10.0, -9.2], [0.0, 0.0], 0.0, (6.0, 2.2)))  # parked at a building

    sequence = []
    for t in range(frames):
        ego = np.array([ego_speed * dt * t, 0.0])
        vol = np.full(grid, FREE, np.uint8)
        rows = (np.arange(x) + 0.5 - x / 2) * VOXEL_SIZE + ego[0]  # world x of each row
        cols = (np.arange(y) + 0.5 - y / 2) * VOXEL_SIZE  # world y of each column
        road = (np.abs(cols)[None, :] < 3.6) | (np.abs(rows[:, None] - 15.0) < 3.6)
        vol[..., 0] = np.where(road, ROAD, SIDEWALK)
        building = (np.abs(cols)[None, :] > 10.0) & (np.abs(rows[:, None] - 15.0) > 8.0)
        vol[building, 1:6] = BUILDING
        for label, start, velocity, yaw_rate, size in agents:
            yaw0 = np.arctan2(velocity[1], velocity[0]) if np.any(velocity) else 0.0
            yaw = yaw0 + yaw_rate * dt * t
            if yaw_rate:  # a constant turn: along an arc
                speed = float(np.hypot(velocity[0], velocity[1]))
                r = speed / yaw_rate
                pos = np.array(start) + r * np.array(
                    [np.sin(yaw) - np.sin(yaw0), np.cos(yaw0) - np.cos(yaw)]
                )
            else:
                pos = np.array(start) + np.array(velocity) * dt * t
            height = 2 if label == PEDESTRIAN else 3
            _street_box(vol, pos - ego, size, yaw, label, height)
        sequence.append(vol)
    frames_ = np.stack(sequence)
    return [(frames_[t : t + 4], frames_[t + 4 : t + 8]) for t in range(frames - 7)]
