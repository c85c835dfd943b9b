"""``fsfnet train``: train FSF-Net stage by stage (also under ``torchrun``).

Examples::

    fsfnet train --data DIR --stage all --preset tiny --out runs/tiny
    fsfnet train --data DIR --stage fusion --out runs/tiny --set train.fusion.epochs=8
    torchrun --nproc_per_node 4 -m fsfnet.cli train --data DIR --preset paper --out runs/paper
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from fsfnet.config import FSFNetConfig

STAGE_CHOICES = ("tokenizer", "predictor", "fusion", "all")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the options of ``fsfnet train``."""
    parser.add_argument("--data", required=True, type=Path, help="dataset folder (gts/ + pickles)")
    parser.add_argument("--stage", choices=STAGE_CHOICES, default="all", help="stage(s) to train")
    parser.add_argument("--preset", choices=("tiny", "paper"), default="tiny", help="sizes")
    parser.add_argument("--config", type=Path, help="JSON config file (replaces the preset)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="PART.FIELD=VALUE",
        help="override one config field, e.g. train.fusion.lr=5e-4 (repeatable)",
    )
    parser.add_argument("--out", type=Path, default=Path("runs/fsfnet"), help="output folder")
    again = parser.add_mutually_exclusive_group()  # where OUT holds an earlier run
    again.add_argument(
        "--resume",
        action="store_true",
        help="continue from OUT/<stage>/last.pt with the run's OUT/config.json (then --set)",
    )
    again.add_argument(
        "--overwrite",
        action="store_true",
        help="train stages afresh even where OUT/<stage> holds an earlier run's checkpoints",
    )
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    parser.add_argument(
        "--threads",
        type=int,
        default=0,
        help="CPU threads of torch (0: torch's default, one per core; on a shared machine 1 "
        "is often several times faster)",
    )


def load_config(preset: str, config_file: Path | None, overrides: list[str]) -> FSFNetConfig:
    """The preset (or the config file), with ``part.field=value`` overrides applied."""
    from fsfnet.config import FSFNetConfig

    cfg = FSFNetConfig.load(config_file) if config_file else FSFNetConfig.preset(preset)
    return cfg.override(overrides) if overrides else cfg


def run(args: argparse.Namespace) -> int:
    """Train; print where the checkpoints and the metrics log are. Returns the exit status."""
    from fsfnet.allocator import keep_freed_memory
    from fsfnet.config import STAGES
    from fsfnet.errors import InputError
    from fsfnet.train.distributed import init_distributed
    from fsfnet.train.runner import StageRun, run_stages

    if not args.data.is_dir():
        raise InputError(f"--data must be a dataset folder, {args.data} is not a folder")
    if args.threads < 0:
        raise InputError(f"--threads must be >= 0, got {args.threads}")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    saved = args.out / "config.json"
    # a resumed run continues with its own config, not the preset's defaults
    keep_saved = args.resume and args.config is None and saved.is_file()
    cfg = load_config(args.preset, saved if keep_saved else args.config, args.overrides)
    stages = STAGES if args.stage == "all" else (args.stage,)
    run = StageRun(args.data, args.out, stages, resume=args.resume, overwrite=args.overwrite)
    ctx = init_distributed(args.device)
    if ctx.device.type == "cpu":
        keep_freed_memory()
    if keep_saved and ctx.is_main:
        changes = f", changed by {len(args.overrides)} --set" if args.overrides else ""
        print(f"resuming with the run's config {saved}{changes}")
    try:
        results = run_stages(cfg, run, ctx)
    finally:
        ctx.close()
    if ctx.is_main:
        for name, result in results.items():
            shown = ", ".join(f"{k} {v:.2f}" for k, v in result.metrics.items() if "_" not in k)
            print(f"{name}: {result.step} steps, {result.epoch} epochs; val {shown or '-'}")
            print(f"  checkpoints: {result.best} (best), {result.last} (last)")
        print(f"metrics log: {args.out / 'metrics.jsonl'}")
    return 0
