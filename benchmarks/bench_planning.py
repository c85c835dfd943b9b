"""Planning on the demo's held-out test scenes: FSF-Net's planning head against the
constant-velocity baseline (L2 and collision rate, paper Table 6 protocol).

    python benchmarks/bench_planning.py                      # trains with `fsfnet demo` first
    python benchmarks/bench_planning.py --checkpoint CKPT --data DIR

Without ``--checkpoint`` it runs ``fsfnet demo --out DEMO`` (about 10 minutes on 2 cores)
unless DEMO already holds a trained model, then scores every window of the ``test`` split
(``val`` where the dataset has no test split, as Occ3D-nuScenes).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demo", type=Path, default=Path("fsfnet-demo"))
    parser.add_argument("--checkpoint", type=Path, help="a trained FSF-Net checkpoint")
    parser.add_argument("--data", type=Path, help="dataset of the checkpoint (default: demo's)")
    parser.add_argument("--split", help="split to score (default: test if written, else val)")
    parser.add_argument(
        "--ego-box", choices=("rotated", "axis-aligned", "reference"), default="rotated"
    )
    args = parser.parse_args()

    from fsfnet.cli import main as cli
    from fsfnet.data.occ3d import OccWindows, info_file_name
    from fsfnet.evaluate import report
    from fsfnet.evaluate.methods import build_method
    from fsfnet.evaluate.runner import evaluate
    from fsfnet.models.fsfnet import FSFNet

    checkpoint = args.checkpoint or args.demo / "train" / "fusion" / "best.pt"
    data = args.data or args.demo / "data"
    if not checkpoint.is_file():
        print(f"no checkpoint at {checkpoint}: running `fsfnet demo --out {args.demo}` first")
        if cli(["demo", "--out", str(args.demo)]) != 0:
            raise SystemExit("the demo failed")
    cfg = FSFNet.load(checkpoint, "cpu").cfg
    split = args.split or ("test" if (data / info_file_name("test")).is_file() else "val")
    windows = OccWindows(data, split, cfg.data.history, cfg.data.future, grid=cfg.data.grid)
    started = time.perf_counter()
    results = evaluate(
        windows,
        [build_method("fsfnet", str(checkpoint), "cpu")],
        ego_box=args.ego_box,
        batch_size=2,
    )
    print(
        f"\n{results.samples} windows of split {split!r}, grid {cfg.data.grid}, "
        f"{time.perf_counter() - started:.0f} s\n"
    )
    print(report.planning_table(results))


if __name__ == "__main__":
    main()
