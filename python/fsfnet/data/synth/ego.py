"""The ego vehicle: a route through the town, a speed profile, and 6-DoF poses."""

from __future__ import annotations

import numpy as np

from fsfnet.data.synth.paths import Path
from fsfnet.data.synth.town import Road, Town, WorldMap
from fsfnet.geometry import yaw_pose

EGO_LENGTH, EGO_WIDTH = 4.084, 1.85
V_MAX = 14.0  # m/s, the fastest the ego drives


def plan_route(
    town: Town, rng: np.random.Generator, length: float, turn_prob: float = 0.45
) -> Path:
    """A lane-level route of at least ``length`` metres from near the origin.

    It follows the right-hand inner lane of road 0 and turns left or right at some
    intersections (a cubic Bezier between the two lanes).
    """
    road: Road = town.roads[0]
    direction = float(rng.choice([-1.0, 1.0]))
    u = float(rng.uniform(-20, 20))
    pieces: list[np.ndarray] = []
    total = 0.0
    while total < length:
        ahead = [
            (cu, other, ov) for cu, other, ov in town.crossings(road) if (cu - u) * direction > 25
        ]
        ahead.sort(key=lambda item: (item[0] - u) * direction)
        if not ahead:  # no crossing left in the town: drive straight on
            end = u + direction * (length - total + 10)
            pieces.append(road.lane(u, end, road.lane_offset(0)).points)
            break
        cu, other, ov = ahead[0]
        if rng.random() >= turn_prob:
            end = cu + direction * 10
            lane = road.lane(u, end, road.lane_offset(0))
            pieces.append(lane.points)
            total += lane.length
            u = end
            continue
        # turn: leave this lane before the crossing, join the other road's lane after it
        left = rng.random() < 0.5
        heading = road.point(cu + direction * 0.5) - road.point(cu)
        new_heading = (
            np.array([-heading[1], heading[0]]) if left else np.array([heading[1], -heading[0]])
        )
        tangent_other = other.point(ov + 0.5) - other.point(ov)
        new_direction = 1.0 if float(new_heading @ tangent_other) > 0 else -1.0
        approach = other.halfwidth + 4.0
        exit_gap = road.halfwidth + 4.0
        lane = road.lane(u, cu - direction * approach, road.lane_offset(0))
        next_lane = other.lane(
            ov + new_direction * exit_gap, ov + new_direction * (exit_gap + 1), other.lane_offset(0)
        )
        p0, p3 = lane.points[-1], next_lane.points[0]
        t0 = p0 - lane.points[-2]
        t3 = next_lane.points[1] - p3
        reach = 0.55 * np.linalg.norm(p3 - p0)
        p1 = p0 + t0 / np.linalg.norm(t0) * reach
        p2 = p3 - t3 / np.linalg.norm(t3) * reach
        t = np.linspace(0, 1, 40)[:, None]
        curve = (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3
        pieces += [lane.points, curve[1:-1]]
        total += lane.length + Path(curve).length
        road, direction, u = other, new_direction, ov + new_direction * exit_gap
    return Path(np.concatenate(pieces))


def drive(route: Path, rng: np.random.Generator, frames: int, interval: float = 0.5) -> np.ndarray:
    """Arc length along ``route`` at each frame: cruising, braking to stops, accelerating.

    A target speed changes every few seconds (sometimes to a stop that lasts a while); the
    speed follows it within acceleration limits and slows for curves.
    """
    dt = 0.1
    steps_per_frame = round(interval / dt)
    accel, brake = rng.uniform(1.2, 2.5), rng.uniform(2.0, 4.0)
    speed = float(rng.choice([0.0, rng.uniform(3, 11)], p=[0.15, 0.85]))
    target, hold = speed, rng.uniform(2, 6)
    s, out = 0.0, []
    for step in range(frames * steps_per_frame):
        if step % steps_per_frame == 0:
            out.append(s)
        hold -= dt
        if hold <= 0:
            target = 0.0 if rng.random() < 0.22 else rng.uniform(3, V_MAX)
            hold = rng.uniform(2, 7) if target == 0.0 else rng.uniform(3, 8)
        curve = float(np.max(route.curvature(s + np.array([0.0, 5.0, 10.0, 15.0]))))
        limit = min(target, np.sqrt(2.0 / max(curve, 1e-3)))
        speed = min(speed + accel * dt, limit) if speed < limit else max(speed - brake * dt, limit)
        s += speed * dt
    return np.asarray(out[:frames])


def ego_poses(
    route: Path, s: np.ndarray, world: WorldMap, rng: np.random.Generator, jitter_deg: float = 0.3
) -> np.ndarray:
    """(T, 4, 4) ego-to-global poses: on the route, on the ground, pitched and rolled by it.

    The body also dives when braking and squats when accelerating (0.25 deg per m/s^2),
    rolls out of turns (0.3 deg per m/s^2 of lateral acceleration), and ``jitter_deg`` adds
    smooth suspension noise.
    """
    xy, yaw = route.at(s)
    # heading is kept while standing still (the route's tangent does not change then)
    z = world.elevation_at(xy).astype(np.float64)
    forward = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
    left = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
    slope_fwd = (world.elevation_at(xy + 2 * forward) - world.elevation_at(xy - 2 * forward)) / 4
    slope_left = (world.elevation_at(xy + 1 * left) - world.elevation_at(xy - 1 * left)) / 2
    speed = np.gradient(s, 0.5) if len(s) > 1 else np.zeros_like(s)
    accel = np.gradient(speed, 0.5) if len(s) > 1 else np.zeros_like(s)
    lateral = speed**2 * route.curvature(s)
    turn = np.sign(np.gradient(yaw)) if len(s) > 1 else np.zeros_like(s)
    noise = rng.standard_normal((2, len(s)))
    noise = (noise + np.roll(noise, 1, axis=1)) / np.sqrt(2)  # a little correlated in time
    deg = np.deg2rad
    pitch = -np.arctan(slope_fwd) - deg(0.25) * accel + deg(jitter_deg) * noise[0]
    roll = np.arctan(slope_left) + deg(0.3) * lateral * turn + deg(jitter_deg) * noise[1]
    poses = np.empty((len(s), 4, 4))
    for t in range(len(s)):
        cp, sp, cr, sr = np.cos(pitch[t]), np.sin(pitch[t]), np.cos(roll[t]), np.sin(roll[t])
        ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        poses[t] = yaw_pose(xy[t, 0], xy[t, 1], yaw[t], z[t])
        poses[t, :3, :3] = poses[t, :3, :3] @ ry @ rx
    return poses
