"""Data pipeline speed and realism: synthetic generation, loader throughput, difficulty.

    python benchmarks/bench_data.py [--scenes 10] [--frames 40] [--workers 2]

Prints, at the real grid (200 x 200 x 16):
- generation speed in frames/s (scene synthesis alone and with writing compressed npz),
  beside the speed needed to make a nuScenes-sized split (700 x 40 frames) in an hour;
- loader throughput in windows/s with ``--workers`` processes and with none (the ratio is
  the figure to trust), beside what a training step of the tiny preset consumes (we assume
  ~5 windows/s: a batch of 2 windows per ~0.4 s CPU step);
- the class distribution's total-variation distance to real Occ3D and the Copy-Paste
  (copy the last frame) IoU / mIoU at Next-1 on the val split (real Occ3D: 30.2 / 21.2).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from fsfnet.data.loader import make_loader
from fsfnet.data.occ3d import OccWindows
from fsfnet.data.synth import SynthConfig, generate, make_scene
from fsfnet.data.synth.command import print_stats

TRAINING_NEEDS_WINDOWS_PER_S = 5.0  # assumed consumption of the tiny preset's training loop
SPLIT_FRAMES_PER_HOUR = 700 * 40 / 3600  # a nuScenes-sized synthetic train split in an hour


def bench_generation(frames: int) -> None:
    make_scene(np.random.default_rng(0), 2, SynthConfig())  # warm-up (sensor tables)
    start = time.perf_counter()
    make_scene(np.random.default_rng([0, 1]), frames, SynthConfig())
    synth = time.perf_counter() - start
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        generate(tmp, scenes=1, frames=frames, seed=1, split_val=0, progress=False)
        written = time.perf_counter() - start
    print(f"generation, one {frames}-frame scene at 200x200x16:")
    print(f"  synthesis only   {frames / synth:7.1f} frames/s  ({synth:.2f} s per scene)")
    print(f"  with npz writing {frames / written:7.1f} frames/s  ({written:.2f} s per scene)")
    print(f"  needed           {SPLIT_FRAMES_PER_HOUR:7.1f} frames/s  (700 x 40 frames in an hour)")


def bench_loader(root: Path, workers: int, batches: int = 24) -> None:
    windows = OccWindows(root, "train")
    rates = {}
    for count in (0, workers):
        loader = make_loader(windows, batch_size=2, shuffle=True, workers=count, seed=0)
        iterator = iter(loader)
        next(iterator)  # start the workers, fill the prefetch queue
        start = time.perf_counter()
        seen = 0
        for _ in range(batches):
            seen += len(next(iterator)["scene"])
        rates[count] = seen / (time.perf_counter() - start)
        del iterator, loader
    print(f"loader, shuffled windows of 4 + 4 frames at 200x200x16 ({len(windows)} windows):")
    print(f"  0 workers        {rates[0]:7.1f} windows/s")
    ratio = rates[workers] / rates[0]
    print(f"  {workers} workers        {rates[workers]:7.1f} windows/s  ({ratio:.2f}x)")
    print(
        f"  needed           {TRAINING_NEEDS_WINDOWS_PER_S:7.1f} windows/s  (tiny preset, assumed)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=10, help="scenes of the realism dataset")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    bench_generation(args.frames)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        generate(tmp, scenes=args.scenes, frames=args.frames, seed=args.seed, progress=False)
        took = time.perf_counter() - start
        print(f"wrote the default dataset ({args.scenes} x {args.frames} frames) in {took:.1f} s")
        bench_loader(Path(tmp), args.workers)
        print("realism of the default synthetic dataset:")
        print_stats(tmp, (200, 200, 16))
        print("  real Occ3D-nuScenes: free 77.5 %, Copy-Paste Next-1 IoU 30.2 mIoU 21.2")


if __name__ == "__main__":
    main()
