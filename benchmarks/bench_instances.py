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

    python benchmarks/bench_instances.py [--scenes 3] [--frames 14] [--grid 200 200 16]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from fsfnet import bevflow
from fsfnet.data.occ3d import OccWindows
from fsfnet.data.synth import generate
from fsfnet.labels import FREE, MOVABLE_CLASSES, VOXEL_SIZE

METHODS = ("copy", "last-pair", "instances")
DYNAMIC = np.isin(np.arange(256), MOVABLE_CLASSES)
STATIC = [c for c in range(17) if c not in MOVABLE_CLASSES]
ROAD, SIDEWALK, BUILDING, CAR, PEDESTRIAN, TRUCK = 11, 13, 15, 4, 7, 10


def forecast(method: str, history: np.ndarray, steps: int) -> np.ndarray:
    if method == "copy":
        return np.repeat(history[-1:], steps, 0)
    return bevflow.forecast(history, steps, motion=method)  # type: ignore[arg-type]


def score(sequences: list[tuple[np.ndarray, np.ndarray]], steps: int) -> dict[str, np.ndarray]:
    """``method -> (steps, 2)``: dynamic IoU and static mIoU in %, per horizon."""
    out = {}
    for method in METHODS:
        dynamic = np.zeros((steps, 2))
        static = np.zeros((steps, len(STATIC), 2))
        for history, future in sequences:
            pred = forecast(method, history, steps)
            for k in range(steps):
                p, g = DYNAMIC[pred[k]], DYNAMIC[future[k]]
                dynamic[k] += [(p & g).sum(), (p | g).sum()]
                for j, c in enumerate(STATIC):
                    pc, gc = pred[k] == c, future[k] == c
                    static[k, j] += [(pc & gc).sum(), (pc | gc).sum()]
        table = np.zeros((steps, 2))
        table[:, 0] = 100 * dynamic[:, 0] / np.maximum(dynamic[:, 1], 1)
        for k in range(steps):
            present = static[k, :, 1] > 0
            table[k, 1] = 100 * np.mean(static[k, present, 0] / static[k, present, 1])
        out[method] = table
    return out


def synth_sequences(
    folder: Path, scenes: int, frames: int, grid: tuple[int, int, int], **knobs: object
) -> list[tuple[np.ndarray, np.ndarray]]:
    data = generate(
        folder, scenes=scenes, frames=frames, seed=77, grid=grid, split_val=0, progress=False,
        **knobs,
    )  # fmt: skip
    windows = OccWindows(data, "train", 4, 4, grid=grid)
    return [(windows[i]["history"], windows[i]["future"]) for i in range(len(windows))]


def _box(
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


def street_sequences(grid: tuple[int, int, int], frames: int, seed: int) -> list:
    """Histories and futures of the street world (see the module's docstring)."""
    rng = np.random.default_rng(seed)
    x, y, _ = grid
    span = x * VOXEL_SIZE / 2
    ego_speed, dt = 5.0, 0.5
    # agents: (label, start xy in world metres, velocity xy m/s, yaw rate rad/s, size)
    agents = []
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
                speed = np.hypot(*velocity)
                r = speed / yaw_rate
                pos = np.array(start) + r * np.array(
                    [np.sin(yaw) - np.sin(yaw0), np.cos(yaw0) - np.cos(yaw)]
                )
            else:
                pos = np.array(start) + np.array(velocity) * dt * t
            height = 2 if label == PEDESTRIAN else 3
            _box(vol, pos - ego, size, yaw, label, height)
        sequence.append(vol)
    frames_ = np.stack(sequence)
    return [(frames_[t : t + 4], frames_[t + 4 : t + 8]) for t in range(frames - 7)]


def print_table(name: str, tables: dict[str, np.ndarray]) -> None:
    steps = len(tables["copy"])
    head = [f"Next-{k + 1}" for k in range(steps)]
    print(f"\n### {name}\n")
    columns = ["dynamic IoU " + head[0], *head[1:], "static mIoU " + head[0], *head[1:]]
    print("| forecast | " + " | ".join(columns) + " |")
    print("|---|" + "---|" * (2 * steps))
    for method, table in tables.items():
        cells = [f"{v:.1f}" for v in table[:, 0]] + [f"{v:.1f}" for v in table[:, 1]]
        print(f"| {method} | " + " | ".join(cells) + " |")
    ratio = tables["instances"][:, 0] / np.maximum(tables["last-pair"][:, 0], 1e-9)
    gain = tables["instances"][:, 0] - tables["last-pair"][:, 0]
    static = tables["instances"][:, 1] - tables["last-pair"][:, 1]
    print(
        "\nper-object / plain dynamic IoU: " + ", ".join(f"{r:.2f}x" for r in ratio)
        + "; difference " + ", ".join(f"{g:+.1f}" for g in gain)
        + "; static mIoU difference " + ", ".join(f"{d:+.2f}" for d in static)
    )  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=3)
    parser.add_argument("--frames", type=int, default=14)
    parser.add_argument("--grid", type=int, nargs=3, default=[200, 200, 16])
    args = parser.parse_args()
    grid = tuple(args.grid)
    worlds = {
        "synthetic town (the generator's defaults)": {},
        "synthetic town, dense traffic": {"density": 2.5},
        "synthetic town, clean labels": {"border_noise": 0.0, "flicker": 0.0, "holes": 0.0},
    }
    with tempfile.TemporaryDirectory(prefix="fsfnet-bench-instances-") as tmp:
        for i, (name, knobs) in enumerate(worlds.items()):
            sequences = synth_sequences(Path(tmp) / str(i), args.scenes, args.frames, grid, **knobs)
            print_table(f"{name}: {len(sequences)} windows", score(sequences, 4))
    sequences = [s for seed in range(args.scenes) for s in street_sequences(grid, 16, seed)]
    print_table(f"street world built here: {len(sequences)} windows", score(sequences, 4))


if __name__ == "__main__":
    main()
