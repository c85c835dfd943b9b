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
from fsfnet.labels import MOVABLE_CLASSES
from fsfnet.testing import street_sequences

METHODS = ("copy", "last-pair", "instances")
DYNAMIC = np.isin(np.arange(256), MOVABLE_CLASSES)
STATIC = [c for c in range(17) if c not in MOVABLE_CLASSES]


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
