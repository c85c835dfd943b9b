"""Traffic: vehicles along lanes, parked cars, cyclists, pedestrians, props; no collisions.

Every agent is a box with a label and a trajectory ``(T, 3)`` of ``x, y, yaw`` in world
metres. Agents whose boxes would overlap one another or the ego at some frame are dropped
(greedily, the earlier-made one wins), so that the traffic stays plausible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fsfnet.data.synth.ego import EGO_LENGTH, EGO_WIDTH
from fsfnet.data.synth.paths import Path
from fsfnet.data.synth.town import Town, WorldMap

# label: (length, width, height) in metres, with a little per-agent variation
SIZES: dict[int, tuple[float, float, float]] = {
    2: (1.8, 0.6, 1.6),  # bicycle (with rider)
    3: (11.0, 2.8, 3.3),  # bus
    4: (4.5, 1.9, 1.6),  # car
    5: (6.0, 2.8, 3.0),  # construction vehicle
    6: (2.1, 0.8, 1.5),  # motorcycle
    7: (0.6, 0.6, 1.75),  # pedestrian
    9: (10.0, 2.5, 3.6),  # trailer
    10: (7.0, 2.5, 3.0),  # truck
}
BICYCLE, BUS, CAR, CONSTRUCTION, MOTORCYCLE, PEDESTRIAN, TRAILER, TRUCK = 2, 3, 4, 5, 6, 7, 9, 10


@dataclass
class Agent:
    label: int
    size: tuple[float, float, float]  # length, width, height
    track: np.ndarray  # (T, 3) x, y, yaw
    group: int  # agents of one group (a truck and its trailer) may touch
    small: bool = False  # may flicker in the ground truth


def _sized(label: int, rng: np.random.Generator) -> tuple[float, float, float]:
    length, width, height = SIZES[label]
    scale = rng.uniform(0.9, 1.1)
    return (length * scale, width * rng.uniform(0.93, 1.07), height * rng.uniform(0.9, 1.1))


def _follow(path: Path, s0: float, speeds: np.ndarray, lateral: float = 0.0) -> np.ndarray:
    """(T, 3) track starting at arc length ``s0`` with per-frame speeds, ``lateral`` m left."""
    s = s0 + np.concatenate([[0.0], np.cumsum(speeds[:-1] * 0.5)])
    xy, yaw = path.at(s)
    if lateral:
        xy = xy + lateral * np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
    return np.concatenate([xy, yaw[:, None]], axis=1)


def _speeds(rng: np.random.Generator, frames: int, mean: float, jitter: float) -> np.ndarray:
    drift = np.cumsum(rng.normal(0, jitter, frames))
    return np.clip(mean + drift - drift.mean(), 0, None)


def make_agents(
    town: Town,
    world: WorldMap,
    ego_track: np.ndarray,
    rng: np.random.Generator,
    frames: int,
    density: float = 1.0,
) -> list[Agent]:
    """Agents near the ego's route, then pruned so that no two boxes ever overlap."""
    nx, ny = world.elevation.shape[:2]
    x0, y0 = world.origin
    x1, y1 = x0 + nx * 0.4, y0 + ny * 0.4
    reach = 20.0 + 14.0 * 0.5 * frames  # agents can drive in from outside the window
    agents: list[Agent] = []
    group = 0

    def add(
        label: int,
        track: np.ndarray,
        size: tuple[float, float, float] | None = None,
        small: bool = False,
    ) -> None:
        nonlocal group
        agents.append(Agent(label, size or _sized(label, rng), track, group, small))
        group += 1

    for road in town.roads:
        lo, hi = (x0, x1) if road.horizontal else (y0, y1)
        lo, hi = lo - reach, hi + reach
        if not _near(road.centreline(lo, hi, 2.0).points, x0, y0, x1, y1):
            continue
        for direction in (1, -1):
            u0, u1 = (lo, hi) if direction > 0 else (hi, lo)
            for index in range(road.lanes):
                lane = road.lane(u0, u1, road.lane_offset(index))
                lane_speed = rng.uniform(4, 13)
                s = rng.uniform(0, 30)
                while s < lane.length:
                    label = int(
                        rng.choice(
                            [CAR, TRUCK, BUS, TRAILER, MOTORCYCLE, CONSTRUCTION],
                            p=[0.835, 0.05, 0.025, 0.035, 0.045, 0.01],
                        )
                    )
                    speeds = _speeds(rng, frames, lane_speed * rng.uniform(0.9, 1.1), 0.3)
                    if label == TRAILER:  # a truck pulling a trailer: one group
                        truck, trailer = _sized(TRUCK, rng), _sized(TRAILER, rng)
                        gap = truck[0] / 2 + trailer[0] / 2 + 0.6
                        agents.append(Agent(TRUCK, truck, _follow(lane, s + gap, speeds), group))
                        agents.append(Agent(TRAILER, trailer, _follow(lane, s, speeds), group))
                        group += 1
                        s += gap
                    else:
                        add(label, _follow(lane, s, speeds))
                    s += rng.exponential(60 / max(density, 1e-3)) + 14
            if road.parking > 0:  # parked cars (and a parked truck now and then)
                strip = road.lane(u0, u1, road.halfwidth - road.parking / 2)
                for s in np.arange(rng.uniform(0, 6), strip.length, 6.5):
                    if rng.random() < 0.3 * density:
                        label = CAR if rng.random() < 0.94 else TRUCK
                        add(label, _follow(strip, s + rng.uniform(-0.8, 0.8), np.zeros(frames)))
            if road.parking > 0 and rng.random() < 0.5:  # a bus waiting at a stop
                strip = road.lane(u0, u1, road.halfwidth - road.parking / 2 - 0.3)
                add(BUS, _follow(strip, rng.uniform(0, strip.length), np.zeros(frames)))
            if road.lanes == 1 or rng.random() < 0.5:  # cyclists on the road edge
                edge = road.lane(u0, u1, road.halfwidth - road.parking - 0.7)
                for s in np.arange(
                    rng.uniform(0, 60), edge.length, rng.exponential(80 / max(density, 1e-3)) + 20
                ):
                    label = BICYCLE if rng.random() < 0.75 else MOTORCYCLE
                    add(
                        label,
                        _follow(edge, s, _speeds(rng, frames, rng.uniform(3, 6), 0.2)),
                        small=True,
                    )
            if road.sidewalk > 0:  # pedestrians, alone or in small groups
                walk = road.lane(u0, u1, road.halfwidth + road.sidewalk / 2)
                back = walk.reversed()
                s = rng.uniform(0, 8)
                while s < walk.length:
                    s += rng.exponential(6 / max(density, 1e-3)) + 1.5
                    speed = 0.0 if rng.random() < 0.25 else rng.uniform(0.8, 1.7)
                    forward = rng.random() < 0.5
                    heading, start = (walk, s) if forward else (back, walk.length - s)
                    for member in range(int(rng.choice([1, 1, 2, 3, 4]))):
                        side = (member - 0.5) * 0.8 if road.sidewalk >= 2 else 0.0
                        lateral = side + rng.uniform(-0.3, 0.3)
                        speeds = _speeds(rng, frames, speed, 0.05)
                        track = _follow(heading, start + rng.uniform(-0.5, 0.5), speeds, lateral)
                        add(PEDESTRIAN, track, small=True)
                    if rng.random() < 0.04:  # a parked bicycle or motorcycle on the sidewalk
                        (px, py), yaw = walk.at(s + 2)
                        label = BICYCLE if rng.random() < 0.6 else MOTORCYCLE
                        add(label, np.tile([px, py, yaw + 0.3], (frames, 1)), small=True)
    for sx, sy, site_yaw in world.construction_sites:
        add(CONSTRUCTION, np.tile([sx, sy, site_yaw], (frames, 1)))
    for px, py, spot_yaw in world.parking_spots:
        add(CAR, np.tile([px, py, spot_yaw + rng.uniform(-0.05, 0.05)], (frames, 1)))
    for prop in world.props:
        track = np.tile([prop.x, prop.y, prop.yaw], (frames, 1))
        agents.append(
            Agent(prop.label, (prop.length, prop.width, prop.height), track, group, small=True)
        )
        group += 1
    agents = [a for a in agents if _in_window(a.track, x0 - 10, y0 - 10, x1 + 10, y1 + 10)]
    # the rare classes first: on a conflict the earlier agent stays
    agents.sort(key=lambda a: a.label not in (CONSTRUCTION, BUS, TRAILER, TRUCK))
    return _without_collisions(agents, ego_track)


def _near(points: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> bool:
    return _in_window(points, x0 - 60, y0 - 60, x1 + 60, y1 + 60)


def _in_window(track: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> bool:
    inside = (track[:, 0] > x0) & (track[:, 0] < x1) & (track[:, 1] > y0) & (track[:, 1] < y1)
    return bool(np.any(inside))


def _without_collisions(agents: list[Agent], ego_track: np.ndarray) -> list[Agent]:
    """Drop agents whose boxes overlap the ego's or an already kept agent's at some frame."""
    ego = Agent(-1, (EGO_LENGTH + 1.0, EGO_WIDTH + 0.6, 1.5), ego_track, -1)
    boxes = [ego, *agents]
    tracks = np.stack([b.track for b in boxes])  # (N, T, 3)
    half = np.array([[b.size[0] / 2, b.size[1] / 2] for b in boxes]) + 0.15  # (N, 2)
    groups = np.array([b.group for b in boxes])
    # candidate pairs: the swept bounding boxes of the two tracks overlap
    radius = np.hypot(half[:, 0], half[:, 1])
    lo = tracks[:, :, :2].min(axis=1) - radius[:, None]  # (N, 2)
    hi = tracks[:, :, :2].max(axis=1) + radius[:, None]
    near = np.all((lo[:, None] <= hi[None, :]) & (lo[None, :] <= hi[:, None]), axis=2)
    near &= groups[:, None] != groups[None, :]
    kept: list[int] = []
    kept_mask = np.zeros(len(boxes), bool)
    for i in range(len(boxes)):
        others = np.flatnonzero(near[i] & kept_mask)
        if others.size and _overlap(tracks[i], half[i], tracks[others], half[others]):
            continue
        kept.append(i)
        kept_mask[i] = True
    return [boxes[j] for j in kept[1:]]


def _overlap(track: np.ndarray, half: np.ndarray, tracks: np.ndarray, halves: np.ndarray) -> bool:
    """Whether box ``(track, half)`` meets any of ``tracks (M, T, 3)`` at some frame.

    Both boxes' axes are tried as separating axes (exact for rectangles).
    """
    one, one_half = np.broadcast_to(track, tracks.shape), np.broadcast_to(half, halves.shape)
    separated = _separated(one, one_half, tracks, halves) | _separated(
        tracks, halves, one, one_half
    )
    return bool((~separated).any())


def _separated(ta: np.ndarray, ha: np.ndarray, tb: np.ndarray, hb: np.ndarray) -> np.ndarray:
    """(M, T) whether an axis of box a separates it from box b."""
    d = tb[..., :2] - ta[..., :2]  # (M, T, 2)
    c, s = np.cos(ta[..., 2]), np.sin(ta[..., 2])
    along, side = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    rel = tb[..., 2] - ta[..., 2]
    ext_a = np.abs(np.cos(rel)) * hb[:, None, 0] + np.abs(np.sin(rel)) * hb[:, None, 1]
    ext_s = np.abs(np.sin(rel)) * hb[:, None, 0] + np.abs(np.cos(rel)) * hb[:, None, 1]
    return (np.abs(along) >= ha[:, None, 0] + ext_a) | (np.abs(side) >= ha[:, None, 1] + ext_s)
