"""Copy-Paste vs BEV-Flow on the synthetic validation split (paper Tables 1-2 shape).

Generates the synthetic dataset if ``--data`` has no validation split, evaluates the
baselines with ``fsfnet.evaluate.runner.evaluate`` and checks the paper's claim that
BEV-Flow beats Copy-Paste at Next-1 on IoU and mIoU. Prints the tables, each method's
throughput, and exits 1 if the claim fails.

    python benchmarks/bench_baselines.py [--data DIR] [--scenes 10] [--frames 40] [--limit N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from fsfnet.data.occ3d import OccWindows, info_file_name
from fsfnet.evaluate.methods import build_method, display_name
from fsfnet.evaluate.report import markdown
from fsfnet.evaluate.runner import evaluate


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="runs/synth-bench", help="dataset folder (git-ignored)")
    parser.add_argument("--scenes", type=int, default=10, help="scenes to synthesise if absent")
    parser.add_argument("--frames", type=int, default=40, help="frames per synthetic scene")
    parser.add_argument("--seed", type=int, default=0, help="synthesis seed")
    parser.add_argument("--grid", type=int, nargs=3, default=[200, 200, 16], metavar="N")
    parser.add_argument("--limit", type=int, default=None, help="evaluate the first N windows")
    parser.add_argument("--protocol", choices=("occworld", "occ3d"), default="occworld")
    parser.add_argument(
        "--method", default="copy,bevflow,bevflow-cv", help="methods (default: all baselines)"
    )
    parser.add_argument("--ego-motion", action="store_true", help="BEV flow with known ego motion")
    return parser.parse_args()


def main() -> int:
    args = parse_args()
    root = Path(args.data)
    grid = tuple(args.grid)
    if not (root / info_file_name("val")).is_file():
        from fsfnet.data.synth import generate

        print(f"synthesising {args.scenes} scenes x {args.frames} frames into {root} ...")
        start = time.perf_counter()
        generate(root, args.scenes, args.frames, args.seed, grid=grid)
        print(f"  done in {time.perf_counter() - start:.1f} s")
    windows = OccWindows(root, "val", 4, 4, grid=grid)
    methods = [build_method(n, ego_motion=args.ego_motion) for n in args.method.split(",")]
    start = time.perf_counter()
    results = evaluate(windows, methods, args.protocol, limit=args.limit)
    elapsed = time.perf_counter() - start
    print(markdown(results))
    print(f"{results.samples} windows of {len(windows.scenes)} val scenes in {elapsed:.1f} s")
    for method in methods:  # throughput of each method alone on a few windows
        batch_start = time.perf_counter()
        evaluate(windows, [method], args.protocol, limit=min(8, len(windows)), progress=False)
        rate = min(8, len(windows)) / (time.perf_counter() - batch_start)
        print(f"  {display_name(method.name):>24}: {rate:6.1f} windows/s (with metrics)")
    copy, flow = results.methods.get("copy"), results.methods.get("bevflow")
    if copy is None or flow is None:
        return 0
    c, f = copy.horizons[0], flow.horizons[0]
    wins = f.iou > c.iou and f.miou > c.miou
    print(
        f"Next-1: BEV-Flow IoU {f.iou:.2f} vs Copy-Paste {c.iou:.2f} ({f.iou - c.iou:+.2f}), "
        f"mIoU {f.miou:.2f} vs {c.miou:.2f} ({f.miou - c.miou:+.2f}) -> "
        + ("BEV-Flow wins, as in the paper" if wins else "FAIL: BEV-Flow does not win")
    )
    return 0 if wins else 1


if __name__ == "__main__":
    sys.exit(main())
