"""Per-object BEV flow (``bevflow.forecast(motion="instances")``) against the plain warp and
copying, on worlds it was not tuned on (not a test; prints a report).

Scores per horizon, over every 4-frame history of each world: the IoU of the dynamic classes
together (car, truck, bus, trailer, construction vehicle, motorcycle, bicycle, pedestrian:
one binary class) and the mIoU of the static classes present; then the ratio of the dynamic
IoU of the per-object forecast to the plain one's.

Worlds: the project's synthetic town (its default, a dense and a clean variant) and a street
world built here, unlike the generator: a straight road and a crossing street, the ego
driving at 5 m/s, cars at 2 to 16 m/s, a car turning at a constant rate, crossing traffic,
pedestrians crossing, a platoon of cars bumper to bumper and a van parked against a building.

On the synthetic town two more rows bound what a per-object forecast can reach: every object
that moves at least a cell a frame, found without error in the last frame (the voxels of its
box there, from the generator's tracks) and carried, composed with BEV flow's own ego motion,
by its true velocity of the last frame pair (``bound-cv``: no forecast of constant velocity
can beat it) or to its true future pose (``bound-future``: no forecast on BEV flow's ego
motion can); the rest is the plain warp of the last frame without those objects.

With ``--ego poses`` every row of the synthetic towns warps by the ego motion of the past
poses at constant acceleration (``fsfnet.ego_motion.future_motion``, the demo model's), not
BEV flow's estimate; the street world has no poses and keeps the estimate.

    python benchmarks/bench_instances.py [--scenes 3] [--frames 14] [--grid 200 200 16]
        [--ego estimated|poses]
"""

from __future__ import annotations

import argparse

import numpy as np

from fsfnet import bevflow
from fsfnet.data.synth import SceneData, SynthConfig, make_scene
from fsfnet.ego_motion import future_motion, step_homographies
from fsfnet.geometry import pixel_to_metric, relative_motions
from fsfnet.labels import FREE, MOVABLE_CLASSES, VOXEL_SIZE
from fsfnet.testing import street_sequences

DYNAMIC = np.isin(np.arange(256), MOVABLE_CLASSES)
STATIC = [c for c in range(17) if c not in MOVABLE_CLASSES]
STEPS = 4


def forecast(method: str, history: np.ndarray, ego: np.ndarray | None = None) -> np.ndarray:
    """``ego``: the future relative ego motions (STEPS, 4, 4) to warp by, or None (BEV
    flow's estimate)."""
    if method == "copy":
        return np.repeat(history[-1:], STEPS, 0)
    kwargs = {} if ego is None else {"ego_motion": ego}
    return bevflow.forecast(history, STEPS, motion=method, **kwargs)  # type: ignore[arg-type]


def pose_motion(scene: SceneData, last: int) -> np.ndarray:
    """The future ego motion (STEPS, 4, 4) the past poses of the history ending at ``last``
    extrapolate (constant acceleration)."""
    return future_motion(relative_motions(scene.poses[last - 3 : last + 1]), STEPS)


def score(windows: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    """``(steps, 2)`` dynamic IoU and static mIoU in %, per horizon, of (history, future,
    forecast) windows."""
    dynamic = np.zeros((STEPS, 2))
    static = np.zeros((STEPS, len(STATIC), 2))
    for _, future, pred in windows:
        for k in range(STEPS):
            p, g = DYNAMIC[pred[k]], DYNAMIC[future[k]]
            dynamic[k] += [(p & g).sum(), (p | g).sum()]
            for j, c in enumerate(STATIC):
                pc, gc = pred[k] == c, future[k] == c
                static[k, j] += [(pc & gc).sum(), (pc | gc).sum()]
    table = np.zeros((STEPS, 2))
    table[:, 0] = 100 * dynamic[:, 0] / np.maximum(dynamic[:, 1], 1)
    for k in range(STEPS):
        present = static[k, :, 1] > 0
        table[k, 1] = 100 * np.mean(static[k, present, 0] / static[k, present, 1])
    return table


def synth_scenes(
    scenes: int, frames: int, grid: tuple[int, int, int], **knobs: object
) -> list[SceneData]:
    """The scenes ``fsfnet synth --seed 77`` writes, with their traffic's tracks."""
    config = SynthConfig(grid=grid, **knobs)  # type: ignore[arg-type]
    return [make_scene(np.random.default_rng([77, i]), frames, config) for i in range(scenes)]


def planar(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def bounds(scene: SceneData, last: int, poses: bool = False) -> dict[str, np.ndarray]:
    """The ``bound-cv`` and ``bound-future`` forecasts of the history ending at frame
    ``last`` (module docstring); ``poses``: on the past poses' ego motion."""
    history = scene.semantics[last - 3 : last + 1].copy()
    grid = history.shape[1:]
    pose = scene.poses[last]
    ego = planar(pose[0, 3], pose[1, 3], np.arctan2(pose[1, 0], pose[0, 0]))
    centres = [(np.arange(n) + 0.5 - n / 2) * VOXEL_SIZE for n in grid[:2]]  # metres, ego frame
    x, y = np.meshgrid(*centres, indexing="ij")
    world = np.einsum("ij,jab->iab", ego, np.stack([x, y, np.ones_like(x)]))
    # BEV flow's ego motion, for the objects and the rest alike (estimated before the objects
    # are lifted out, as the other rows see the history)
    pair, _ = bevflow.estimate_homography(*bevflow.height_map(history[-2:]))
    movers = []
    for agent in scene.agents:
        step = agent.track[last, :2] - agent.track[last - 1, :2]
        if np.hypot(*step) < VOXEL_SIZE:
            continue
        local = np.linalg.inv(planar(*agent.track[last])) @ world.reshape(3, -1)
        length, width, _ = agent.size
        inside = (np.abs(local[0]) <= length / 2 + VOXEL_SIZE) & (
            np.abs(local[1]) <= width / 2 + VOXEL_SIZE
        )
        voxels = inside.reshape(grid[:2])[..., None] & (history[-1] == agent.label)
        if voxels.any():
            movers.append((agent, voxels))
            history[-1][voxels] = FREE
    steps = np.repeat(pair[None], STEPS, 0)  # (STEPS, 3, 3): frame k - 1 -> frame k
    if poses:
        steps = step_homographies(pose_motion(scene, last), grid)
    rest = bevflow.forecast(history, STEPS, ego_motion=steps)
    ahead = [np.eye(3)]
    for k in range(STEPS):
        ahead.append(steps[k] @ ahead[-1])  # the last frame -> future frame k + 1
    out = {"bound-cv": rest, "bound-future": rest.copy()}
    to_metric = pixel_to_metric(grid)
    for agent, voxels in movers:
        i, j, z = np.nonzero(voxels)
        pixels = np.stack([j, i, np.ones_like(i)]).astype(float)  # (u, v, 1)
        track = agent.track
        for k in range(1, STEPS + 1):
            constant = track[last] + k * (track[last] - track[last - 1])
            for name, pose in (("bound-cv", constant), ("bound-future", track[last + k])):
                motion = np.linalg.inv(ego) @ planar(*pose) @ np.linalg.inv(planar(*track[last]))
                h = np.linalg.inv(to_metric) @ (motion @ ego) @ to_metric
                p = ahead[k] @ h @ pixels
                u, v = np.rint(p[0] / p[2]).astype(int), np.rint(p[1] / p[2]).astype(int)
                ok = (v >= 0) & (v < grid[0]) & (u >= 0) & (u < grid[1])
                out[name][k - 1, v[ok], u[ok], z[ok]] = agent.label
    return out


def print_table(name: str, tables: dict[str, np.ndarray]) -> None:
    head = [f"Next-{k + 1}" for k in range(STEPS)]
    print(f"\n### {name}\n")
    columns = ["dynamic IoU " + head[0], *head[1:], "static mIoU " + head[0], *head[1:]]
    print("| forecast | " + " | ".join(columns) + " |")
    print("|---|" + "---|" * (2 * STEPS))
    for method, table in tables.items():
        cells = [f"{v:.1f}" for v in table[:, 0]] + [f"{v:.1f}" for v in table[:, 1]]
        print(f"| {method} | " + " | ".join(cells) + " |")
    for method in [m for m in ("instances", "bound-cv", "bound-future") if m in tables]:
        ratio = tables[method][:, 0] / np.maximum(tables["last-pair"][:, 0], 1e-9)
        gain = tables[method][:, 0] - tables["last-pair"][:, 0]
        static = tables[method][:, 1] - tables["last-pair"][:, 1]
        print(
            f"\n{method} / plain dynamic IoU: " + ", ".join(f"{r:.2f}x" for r in ratio)
            + "; difference " + ", ".join(f"{g:+.1f}" for g in gain)
            + "; static mIoU difference " + ", ".join(f"{d:+.2f}" for d in static)
        )  # fmt: skip


def report(
    name: str,
    windows: list[tuple[np.ndarray, np.ndarray]],
    bounds: dict[str, list[np.ndarray]] | None = None,
    egos: list[np.ndarray] | None = None,
) -> None:
    """``egos``: per window the future ego motion to warp by (None: BEV flow's estimate)."""
    ego: list[np.ndarray | None] = list(egos) if egos is not None else [None] * len(windows)
    tables = {
        method: score(
            [(h, f, forecast(method, h, e)) for (h, f), e in zip(windows, ego, strict=True)]
        )
        for method in ("copy", "last-pair", "instances")
    }
    for method, forecasts in (bounds or {}).items():
        tables[method] = score([(h, f, b) for (h, f), b in zip(windows, forecasts, strict=True)])
    print_table(f"{name}: {len(windows)} windows", tables)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=3)
    parser.add_argument("--frames", type=int, default=14)
    parser.add_argument("--grid", type=int, nargs=3, default=[200, 200, 16])
    parser.add_argument("--ego", choices=("estimated", "poses"), default="estimated")
    args = parser.parse_args()
    poses = args.ego == "poses"
    grid = tuple(args.grid)
    worlds = {
        "synthetic town (the generator's defaults)": {},
        "synthetic town, dense traffic": {"density": 2.5},
        "synthetic town, clean labels": {"border_noise": 0.0, "flicker": 0.0, "holes": 0.0},
    }
    for name, knobs in worlds.items():
        scenes = synth_scenes(args.scenes, args.frames, grid, **knobs)
        lasts = [(s, t) for s in scenes for t in range(3, args.frames - STEPS)]
        windows = [
            (s.semantics[t - 3 : t + 1], s.semantics[t + 1 : t + 1 + STEPS]) for s, t in lasts
        ]
        per_window = [bounds(s, t, poses) for s, t in lasts]
        egos = [pose_motion(s, t) for s, t in lasts] if poses else None
        keys = per_window[0]
        report(name, windows, {key: [b[key] for b in per_window] for key in keys}, egos)
    sequences = [s for seed in range(args.scenes) for s in street_sequences(grid, 16, seed)]
    report("street world built here", sequences)


if __name__ == "__main__":
    main()
