"""One synthetic scene: town, ego drive, traffic, per-frame ego-centred crops and masks.

A frame is the world seen from the ego: for each voxel of the ego grid, the nearest world
voxel (the world stores heights relative to the local ground, so hills and the ego's pitch
and roll tilt the ground in the frame), then the agents drawn as boxes, then the
imperfections of real ground truth: columns no sensor ever saw are free, small objects
flicker, and labels at object borders are noisy.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from fsfnet.data.synth.agents import Agent, make_agents
from fsfnet.data.synth.ego import V_MAX, drive, ego_poses, plan_route
from fsfnet.data.synth.sensors import Sensors
from fsfnet.data.synth.town import GROUND_K, WorldMap, make_town, render_town, smooth_noise
from fsfnet.errors import InputError
from fsfnet.labels import FREE, VOXEL_SIZE


@dataclass
class SynthConfig:
    """Knobs of the synthetic world (defaults: the hard, realistic setting)."""

    grid: tuple[int, int, int] = (200, 200, 16)
    border_noise: float = 0.2  # chance that a voxel on a class border takes its neighbour's label
    flicker: float = 0.15  # chance that a small object is missing from a frame
    occlusion: bool = True  # columns that no sensor ever saw in the scene are free
    holes: float = 0.04  # fraction of the world in blobs the sensors never return (dark, wet)
    density: float = 1.0  # traffic density multiplier
    hills: float = 1.0  # ground elevation amplitude in metres
    roughness: float = 0.4  # share of the ground one voxel higher, in patches a few m across
    pose_jitter_deg: float = 0.5  # pitch and roll noise of the ego (suspension)

    def validate(self) -> None:
        if len(self.grid) != 3 or min(self.grid) < 1 or self.grid[2] < 4:
            raise InputError(f"grid must be (X, Y, Z) with Z >= 4, got {self.grid}")
        if max(self.grid[:2]) > MAX_SIDE or self.grid[2] > MAX_HEIGHT:
            raise InputError(
                f"grid must be at most {MAX_SIDE} x {MAX_SIDE} x {MAX_HEIGHT} voxels "
                f"({MAX_SIDE * 0.4:.0f} m square, {MAX_HEIGHT * 0.4:.1f} m tall: above that the "
                f"synthetic world is empty), got {self.grid}"
            )
        for name in ("border_noise", "flicker", "holes", "roughness"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise InputError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.density < 0 or self.hills < 0 or self.pose_jitter_deg < 0:
            raise InputError("density, hills and pose_jitter_deg must be >= 0")


MAX_SIDE = 1024  # voxels along X and Y (Occ3D: 200)
MAX_HEIGHT = 64  # voxels along Z (Occ3D: 16)


@dataclass
class SceneData:
    semantics: np.ndarray  # uint8 (T, X, Y, Z)
    mask_lidar: np.ndarray  # bool (T, X, Y, Z)
    mask_camera: np.ndarray  # bool (T, X, Y, Z)
    poses: np.ndarray  # float64 (T, 4, 4) ego-to-global
    agents: list[Agent] = field(default_factory=list)  # the traffic, tracks in world metres


@lru_cache(maxsize=4)
def sensors_for(grid: tuple[int, int, int]) -> Sensors:
    return Sensors(grid)


class _Cropper:
    """Samples world voxels for every voxel of the ego grid at a pose."""

    def __init__(self, world: WorldMap, grid: tuple[int, int, int]) -> None:
        size_x, size_y, self.size_z = grid
        self.world, self.grid = world, grid
        self.x = -size_x * VOXEL_SIZE / 2 + VOXEL_SIZE * (np.arange(size_x) + 0.5)
        self.y = -size_y * VOXEL_SIZE / 2 + VOXEL_SIZE * (np.arange(size_y) + 0.5)
        # free padding below and above, so that a shifted column window never leaves the array
        self.pad = self.size_z
        self.refresh()

    def refresh(self) -> None:
        """Re-read the world labels (after never-seen columns were cleared)."""
        labels = self.world.labels
        pad = np.full((*labels.shape[:2], self.pad), FREE, np.uint8)
        self.columns = np.concatenate([pad, labels, pad], axis=2)
        self.flat = self.columns.reshape(-1)

    def crop(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(X, Y, Z) uint8 static frame, world column indices (a, b) and ego ground index.

        The ego voxel ``k`` of a column reads world level ``k + shift``, where ``shift`` is
        the height of the ego frame's origin plane above the local ground, in voxels (the
        tilt inside one column, under a millimetre, is ignored).
        """
        rot, t = pose[:3, :3], pose[:3, 3]
        wx = rot[0, 0] * self.x[:, None] + rot[0, 1] * self.y[None, :] + t[0]
        wy = rot[1, 0] * self.x[:, None] + rot[1, 1] * self.y[None, :] + t[1]
        a, b = self.world.index(np.stack([wx, wy], axis=-1))
        nx, ny, _ = self.world.labels.shape
        valid = (a >= 0) & (a < nx) & (b >= 0) & (b < ny)
        a, b = np.clip(a, 0, nx - 1), np.clip(b, 0, ny - 1)
        height = rot[2, 0] * self.x[:, None] + rot[2, 1] * self.y[None, :] + t[2]
        shift = np.round((height - self.world.elevation[a, b]) / VOXEL_SIZE).astype(np.int64)
        shift = np.clip(shift, -self.pad, self.columns.shape[2] - self.pad - self.size_z)
        depth = self.columns.shape[2]
        first = (a * ny + b) * depth + self.pad + shift  # (X, Y) flat index of ego voxel 0
        frame = self.flat[first[..., None] + np.arange(self.size_z)]  # (X, Y, Z)
        frame[~valid] = FREE
        return frame, a, b, GROUND_K - shift


def _draw_agent(
    frame: np.ndarray, ground_k: np.ndarray, agent: Agent, t: int, pose: np.ndarray
) -> None:
    size_x, size_y, size_z = frame.shape
    x, y, yaw = agent.track[t]
    ego_yaw = np.arctan2(pose[1, 0], pose[0, 0])
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    dx, dy = x - pose[0, 3], y - pose[1, 3]
    ex, ey = c * dx + s * dy, -s * dx + c * dy  # agent centre in the ego frame
    length, width, height = agent.size
    reach = 0.5 * np.hypot(length, width) + VOXEL_SIZE
    i0 = max(int(np.floor((ex - reach) / VOXEL_SIZE + size_x / 2)), 0)
    i1 = min(int(np.ceil((ex + reach) / VOXEL_SIZE + size_x / 2)), size_x)
    j0 = max(int(np.floor((ey - reach) / VOXEL_SIZE + size_y / 2)), 0)
    j1 = min(int(np.ceil((ey + reach) / VOXEL_SIZE + size_y / 2)), size_y)
    if i1 <= i0 or j1 <= j0:
        return
    px = (np.arange(i0, i1) + 0.5 - size_x / 2) * VOXEL_SIZE - ex
    py = (np.arange(j0, j1) + 0.5 - size_y / 2) * VOXEL_SIZE - ey
    rc, rs = np.cos(yaw - ego_yaw), np.sin(yaw - ego_yaw)
    along = rc * px[:, None] + rs * py[None, :]
    side = -rs * px[:, None] + rc * py[None, :]
    ii, jj = np.nonzero((np.abs(along) <= length / 2) & (np.abs(side) <= width / 2))
    if ii.size == 0:  # thinner than a voxel: take the centre column
        ii, jj = (
            np.array([int(ex / VOXEL_SIZE + size_x / 2) - i0]),
            np.array([int(ey / VOXEL_SIZE + size_y / 2) - j0]),
        )
        ok = (ii >= 0) & (ii < i1 - i0) & (jj >= 0) & (jj < j1 - j0)
        ii, jj = ii[ok], jj[ok]
    ii, jj = ii + i0, jj + j0
    levels = max(1, round(height / VOXEL_SIZE))
    k = ground_k[ii, jj][:, None] + 1 + np.arange(levels)[None, :]  # (N, levels)
    ii, jj = np.broadcast_to(ii[:, None], k.shape), np.broadcast_to(jj[:, None], k.shape)
    keep = (k >= 0) & (k < size_z)
    ii, jj, k = ii[keep], jj[keep], k[keep]
    free = frame[ii, jj, k] == FREE
    frame[ii[free], jj[free], k[free]] = agent.label


def _border_noise(frame: np.ndarray, chance: float, rng: np.random.Generator) -> None:
    """Voxels with a differently labelled horizontal neighbour take its label with ``chance``."""
    if chance <= 0:
        return
    padded = np.pad(frame, ((1, 1), (1, 1), (0, 0)), mode="edge")
    neighbours = (padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:])
    border = np.zeros(frame.shape, bool)
    for n in neighbours:
        border |= n != frame
    idx = np.flatnonzero(border)
    idx = idx[rng.random(idx.size) < chance]
    direction = rng.integers(0, 4, idx.size)
    stacked = np.stack([n.reshape(-1)[idx] for n in neighbours])  # (4, N)
    frame.reshape(-1)[idx] = stacked[direction, np.arange(idx.size)]


def make_scene(rng: np.random.Generator, frames: int, config: SynthConfig) -> SceneData:
    """Generate one scene of ``frames`` frames (0.5 s apart) with ``config``."""
    config.validate()
    grid = tuple(config.grid)
    reach = V_MAX * 0.5 * frames + 60
    town = make_town(rng, reach + 150)
    route = plan_route(town, rng, reach)
    s = drive(route, rng, frames)
    xy, yaw = route.at(s)
    margin = 0.5 * VOXEL_SIZE * float(np.hypot(grid[0], grid[1])) + 8
    bounds = (
        xy[:, 0].min() - margin,
        xy[:, 1].min() - margin,
        xy[:, 0].max() + margin,
        xy[:, 1].max() + margin,
    )
    world = render_town(town, bounds, grid[2], rng, config.hills, config.roughness)
    poses = ego_poses(route, s, world, rng, config.pose_jitter_deg)
    agents = make_agents(
        town, world, np.concatenate([xy, yaw[:, None]], axis=1), rng, frames, config.density
    )
    sensors = sensors_for(grid)
    cropper = _Cropper(world, grid)  # type: ignore[arg-type]

    if config.occlusion or config.holes > 0:
        seen = np.zeros(world.elevation.shape, bool)
        if config.occlusion:
            for t in range(frames):
                static, a, b, _ = cropper.crop(poses[t])
                visible = sensors.seen_columns(static)
                seen[a[visible], b[visible]] = True
            # lidar sweeps aggregated over a scene blur the edges of what was seen
            grown = seen.copy()
            grown[1:] |= seen[:-1]
            grown[:-1] |= seen[1:]
            grown[:, 1:] |= seen[:, :-1]
            grown[:, :-1] |= seen[:, 1:]
            seen = grown
        else:
            seen[:] = True
        if config.holes > 0:
            noise = smooth_noise(world.elevation.shape, 15, rng)
            seen &= noise < np.quantile(noise, 1 - config.holes)
        world.labels[~seen] = FREE
        cropper.refresh()

    semantics = np.empty((frames, *grid), np.uint8)
    lidar = np.empty((frames, *grid), bool)
    camera = np.empty((frames, *grid), bool)
    tracks = (
        np.stack([agent.track[:, :2] for agent in agents]) if agents else np.zeros((0, frames, 2))
    )
    near = np.abs(tracks - poses[None, :, :2, 3]).max(axis=2) < margin  # (N, T)
    for t in range(frames):
        frame, _, _, ground_k = cropper.crop(poses[t])
        for n in np.flatnonzero(near[:, t]):
            agent = agents[n]
            if agent.small and rng.random() < config.flicker:
                continue
            _draw_agent(frame, ground_k, agent, t, poses[t])
        _border_noise(frame, config.border_noise, rng)
        semantics[t] = frame
        lidar[t], camera[t] = sensors.masks(frame)
    return SceneData(semantics, lidar, camera, poses, agents)
