"""The selective scan at the shapes the model really runs (not a test; prints a report).

Records every ``selective_scan`` call of one training forward of the tokenizer and the
predictor (the trainer's own inputs, ``tiny`` preset at the demo's 64 x 64 x 16 grid and
``paper`` at 200 x 200 x 16), then replays each call's inputs through the scan forms, forward
alone and forward + backward, in this process. The baseline is ``loop``, the CPU form before
the fused Rust scan; the ratio is its time over each form's.

Usage::

    python benchmarks/bench_scan.py                       # tiny and paper (~3 min)
    python benchmarks/bench_scan.py --presets tiny --threads 1 2
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch
from torch import Tensor

from bench_step_efficiency import GRIDS, small_dataset
from bench_train import _median_seconds
from fsfnet.config import FSFNetConfig
from fsfnet.models import mamba
from fsfnet.models.fsfnet import FSFNet
from fsfnet.models.scan import selective_scan

STAGES = ("tokenizer", "predictor")
FORMS = ("loop", "fused")


def recorded_calls(preset: str, data: Path) -> dict[str, list[tuple[list[Tensor], dict]]]:
    """Inputs of every scan call of one training forward, per stage."""
    from fsfnet.data.loader import collate
    from fsfnet.data.occ3d import OccWindows
    from fsfnet.train.stages import STAGE_TYPES

    grid = GRIDS[preset]
    cfg = FSFNetConfig.preset(preset).override([f"data.grid={list(grid)}"])
    model = FSFNet(cfg)
    windows = OccWindows(data, "train", grid=grid)
    batch = collate([windows[i] for i in range(cfg.train.batch_size)])
    calls: dict[str, list[tuple[list[Tensor], dict]]] = {}
    for name in STAGES:
        stage = STAGE_TYPES[name](model, torch.device("cpu"))
        inputs = stage.inputs(batch)
        recorded: list[tuple[list[Tensor], dict]] = []

        def record(*args, recorded=recorded, **kwargs):
            kept = {k: v for k, v in kwargs.items() if k != "method"}
            recorded.append(([a.detach().clone() for a in args], kept))
            return selective_scan(*args, **kwargs)

        mamba.selective_scan = record
        try:
            with torch.no_grad():
                stage.module.train()(**inputs)
        finally:
            mamba.selective_scan = selective_scan
        calls[name] = recorded
    return calls


def replay(calls: list[tuple[list[Tensor], dict]], form: str, backward: bool) -> None:
    """Every recorded call through scan form ``form``, with a backward pass when asked."""
    for args, kwargs in calls:
        if backward:
            leaves = [a.clone().requires_grad_(a.is_floating_point()) for a in args]
            y = selective_scan(*leaves, method=form, **kwargs)
            y.sum().backward()
        else:
            with torch.no_grad():
                selective_scan(*args, method=form, **kwargs)


def milliseconds(calls: list, form: str, backward: bool, repeats: int) -> float:
    return 1e3 * _median_seconds(lambda: replay(calls, form, backward), repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "paper"], choices=list(GRIDS))
    parser.add_argument("--threads", type=int, nargs="+", default=[1])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print("| preset | stage | calls | threads | pass | loop ms | fused ms | loop / fused |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory(prefix="fsfnet-bench-scan-") as tmp:
        for preset in args.presets:
            data = small_dataset(Path(tmp) / preset, preset)
            torch.manual_seed(0)
            for stage, calls in recorded_calls(preset, data).items():
                for threads in args.threads:
                    torch.set_num_threads(threads)
                    for backward in (False, True):
                        ms = {
                            form: milliseconds(calls, form, backward, args.repeats)
                            for form in FORMS
                        }
                        print(
                            f"| {preset} | {stage} | {len(calls)} | {threads} | "
                            f"{'fwd+bwd' if backward else 'fwd'} | {ms['loop']:.1f} | "
                            f"{ms['fused']:.1f} | {ms['loop'] / ms['fused']:.1f}x |"
                        )


if __name__ == "__main__":
    main()
