"""Training and end-to-end benchmark of FSF-Net (not a test; prints a report).

1. The demo's accuracy table after its training budget (``fsfnet demo``), with the target
   FSF-Net above both BEV-Flow and VQ-Mamba in mIoU at every horizon.
2. Parameter counts of the ``paper`` preset, per part.
3. CPU inference latency of the full model at the ``paper`` preset (one 4-frame
   200 x 200 x 16 history), beside its parts run in the same process (BEV flow alone,
   VQ-Mamba alone) as baselines.
4. Training throughput (samples/s) of each stage at the ``tiny`` preset, beside the data
   loader's own throughput in the same process (the ceiling a training step can reach).

Usage::

    python benchmarks/bench_train.py                        # everything (~15 min on 2 cores)
    python benchmarks/bench_train.py --demo-results DIR     # reuse a finished demo's results
    python benchmarks/bench_train.py --demo-only --ablation --minutes 40 --train-scenes 20 \
        --frames 40                                          # the demo at 4x its budget
    python benchmarks/bench_train.py --skip-demo --grid 64 64 16
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from fsfnet.config import FSFNetConfig
from fsfnet.models.fsfnet import FSFNet

PARTS = ("tokenizer", "predictor", "fusion", "planning")
DEFAULT_THREADS = torch.get_num_threads()


def demo_table(args: argparse.Namespace) -> None:
    """Run (or read) the demo and print its table and the learning checks: VQ-Mamba against
    Copy-Paste, FSF-Net against the better of BEV-Flow and VQ-Mamba (and the no-vq fusion),
    the predictor against repeating its input, the planning head against the baselines."""
    if args.demo_results is None:
        from fsfnet.cli import main

        out = Path(tempfile.mkdtemp(prefix="fsfnet-bench-demo-"))
        command = ["demo", "--out", str(out), "--minutes", str(args.minutes), "--pictures", "0"]
        command += ["--train-scenes", str(args.train_scenes), "--frames", str(args.frames)]
        if args.demo_grid:
            command += ["--grid", *map(str, args.demo_grid)]
        if args.ablation:
            command.append("--ablation")
        started = time.perf_counter()
        main(command)
        print(f"demo wall time: {time.perf_counter() - started:.0f} s")
    else:
        out = args.demo_results
    results = json.loads((out / "results.json").read_text())
    methods = results["methods"]
    print(f"\n## Demo accuracy ({results['protocol']} protocol, {results['samples']} windows)\n")
    horizons = [row["horizon"] for row in methods["fsfnet"]]
    head = ["Method", *(f"Next-{h} IoU" for h in horizons), *(f"Next-{h} mIoU" for h in horizons)]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for name, rows in methods.items():
        cells = [f"{r['iou']:.2f}" for r in rows] + [f"{r['miou']:.2f}" for r in rows]
        print(f"| {name} | " + " | ".join(cells) + " |")

    def gap(a: str, b: str | tuple[str, ...], metric: str) -> str:
        others = (b,) if isinstance(b, str) else b
        return ", ".join(
            f"{methods[a][i][metric] - max(methods[o][i][metric] for o in others):+.2f}"
            for i in range(len(horizons))
        )

    print("\n## Learning checks (Next-1..F)\n")
    print(
        f"VQ-Mamba - Copy-Paste: mIoU {gap('vq-mamba', 'copy', 'miou')}; "
        f"IoU {gap('vq-mamba', 'copy', 'iou')}"
    )
    # the paper's; the ones a past-pose model reads (single homography, per object)
    for bev in (
        "bevflow",
        "bevflow-poses",
        "bevflow-instances-poses",
        "bevflow-instances-poses-edge",
    ):
        if bev in methods:
            best = (bev, "vq-mamba")
            print(
                f"FSF-Net - max({bev}, VQ-Mamba): mIoU {gap('fsfnet', best, 'miou')}; "
                f"IoU {gap('fsfnet', best, 'iou')}"
            )
    # the demo's --ablation fusions
    for ablation in ("no-vq", "fsfnet-last-pair", "fsfnet-instances", "fsfnet-free-edge"):
        if ablation in methods:
            print(
                f"FSF-Net - {ablation} fusion: mIoU {gap('fsfnet', ablation, 'miou')}; "
                f"IoU {gap('fsfnet', ablation, 'iou')}"
            )
    predictor = out / "train" / "predictor" / "best.pt"
    if predictor.is_file():
        from fsfnet.demo import predictor_summary

        print(predictor_summary(predictor))
    for name, plan in results.get("planning", {}).items():
        l2, hit = plan["l2"], plan["collision"]
        print(
            f"planning {name}: L2 {l2['1s']:.2f} / {l2['2s']:.2f} m, "
            f"collision {hit['1s']:.2f} / {hit['2s']:.2f} % at 1 s / 2 s"
        )


def parameter_counts() -> FSFNet:
    """Print the paper preset's parameters per part; return the model."""
    torch.manual_seed(0)
    model = FSFNet(FSFNetConfig.preset("paper")).eval()
    print("\n## Parameters (paper preset)\n")
    print("| part | parameters |\n|---|---|")
    total = 0
    for part in PARTS:
        count = sum(p.numel() for p in getattr(model, part).parameters())
        total += count
        print(f"| {part} | {count / 1e6:.2f} M |")
    print(f"| **total** | **{total / 1e6:.2f} M** |")
    return model


def _median_seconds(function: Callable[[], object], repeats: int) -> float:
    function()  # warm-up
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return statistics.median(times)


def inference_latency(model: FSFNet, repeats: int) -> None:
    """Median CPU latency of one forecast at the paper preset, with its parts as baselines."""
    from fsfnet.data.synth import make_scene
    from fsfnet.data.synth.scene import SynthConfig

    scene = make_scene(np.random.default_rng(0), 4, SynthConfig(grid=model.cfg.data.grid))
    history = scene.semantics[None]  # (1, 4, 200, 200, 16)
    tensor = torch.from_numpy(history).long()
    with torch.no_grad():
        bev = _median_seconds(lambda: model.bev_forecast(history), repeats)
        vq = _median_seconds(lambda: model.vq_forecast(tensor), repeats)
        full = _median_seconds(lambda: model.forecast(history), repeats)
    print(
        f"\n## CPU inference latency (paper preset, 1 x 4 x {model.cfg.data.grid}, "
        f"{torch.get_num_threads()} threads, median of {repeats})\n"
    )
    print("| stage | seconds | share of FSF-Net |\n|---|---|---|")
    for name, seconds in (("BEV flow (Rust)", bev), ("VQ-Mamba", vq), ("FSF-Net (all)", full)):
        print(f"| {name} | {seconds:.3f} | {seconds / full:.2f} |")


def training_throughput(args: argparse.Namespace, threads: int) -> None:
    """Samples/s of each stage at the tiny preset with ``threads`` CPU threads, beside the
    loader's own rate."""
    torch.set_num_threads(threads)
    from fsfnet.data.loader import collate
    from fsfnet.data.occ3d import OccWindows
    from fsfnet.data.synth import generate
    from fsfnet.train.distributed import DistContext
    from fsfnet.train.runner import StageRun, run_stages

    grid = tuple(args.grid)
    with tempfile.TemporaryDirectory(prefix="fsfnet-bench-train-") as tmp:
        data = generate(
            Path(tmp) / "data", scenes=3, frames=16, seed=0, grid=grid, split_val=1, progress=False
        )
        windows = OccWindows(data, "train", grid=grid)
        loader = torch.utils.data.DataLoader(windows, batch_size=2, collate_fn=collate)  # type: ignore[arg-type]
        started = time.perf_counter()
        count = sum(batch["history"].shape[0] for batch in loader)
        loader_rate = count / (time.perf_counter() - started)

        overrides = [f"data.grid={list(grid)}", "train.val_batches=1", "train.log_every=1"]
        overrides += [f"train.{s}.steps={args.steps}" for s in ("tokenizer", "predictor", "fusion")]
        cfg = FSFNetConfig.preset("tiny").override(overrides)
        out = Path(tmp) / "run"
        run_stages(cfg, StageRun(data, out), DistContext())
        log = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    print(
        f"\n## Training throughput (tiny preset, grid {grid}, batch {cfg.train.batch_size}, "
        f"{torch.get_num_threads()} threads; first step of each stage left out)\n"
    )
    print("| stage | samples/s | step s | loader samples/s (same data) |\n|---|---|---|---|")
    for stage in ("tokenizer", "predictor", "fusion"):
        train = [r for r in log if r["stage"] == stage and r.get("split") == "train"]
        rates = [r["samples_per_s"] for r in train]
        rate = statistics.median(rates[1:] or rates)
        print(f"| {stage} | {rate:.2f} | {cfg.train.batch_size / rate:.2f} | {loader_rate:.1f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demo-results", type=Path, help="folder of a finished demo run")
    parser.add_argument("--skip-demo", action="store_true")
    parser.add_argument("--demo-only", action="store_true", help="the demo part alone")
    parser.add_argument("--minutes", type=float, default=10.0, help="demo budget")
    parser.add_argument("--demo-grid", type=int, nargs=3, help="demo grid (default: the demo's)")
    parser.add_argument("--train-scenes", type=int, default=8, help="demo training scenes")
    parser.add_argument("--frames", type=int, default=30, help="demo frames per scene")
    parser.add_argument("--ablation", action="store_true", help="demo with the no-vq fusion")
    parser.add_argument("--grid", type=int, nargs=3, default=[64, 64, 16], help="throughput grid")
    parser.add_argument("--steps", type=int, default=6, help="steps per stage for throughput")
    parser.add_argument("--repeats", type=int, default=3, help="latency repeats")
    args = parser.parse_args()
    if not args.skip_demo:
        demo_table(args)
    if args.demo_only:
        return
    model = parameter_counts()
    inference_latency(model, args.repeats)
    del model
    # one thread against torch's default (one per core), in the same process: on a shared
    # machine the second thread can cost far more in waiting than it computes
    for threads in sorted({1, DEFAULT_THREADS}):
        training_throughput(args, threads)


if __name__ == "__main__":
    main()
