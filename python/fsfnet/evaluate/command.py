"""``fsfnet eval``: score forecasting methods on a dataset split, print the paper's tables.

Example::

    fsfnet eval --data DIR --split val --method copy,bevflow --out runs/eval --vis 4
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fsfnet.errors import CheckpointError, InputError
from fsfnet.labels import GRID_SHAPE

if TYPE_CHECKING:
    from fsfnet.config import FSFNetConfig


def add_data_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments shared by ``fsfnet eval`` and ``fsfnet vis``."""
    parser.add_argument("--data", required=True, help="dataset folder holding gts/ and pickles")
    parser.add_argument("--split", default="val", help="split name (default: val)")
    parser.add_argument("--info-file", default=None, help="info pickle, if not in --data")
    parser.add_argument(
        "--method",
        default="copy,bevflow",
        help="comma-separated methods: copy, bevflow, bevflow-cv, bevflow-instances, "
        "bevflow-poses, bevflow-instances-poses (each BEV flow also with -edge: the band "
        "entering the grid extended from its edge), or learned ones (fsfnet, vq-mamba, ...) "
        "with --checkpoint (default: copy,bevflow)",
    )
    parser.add_argument("--checkpoint", default=None, help="FSF-Net checkpoint for learned methods")
    parser.add_argument("--device", default=None, help="torch device for learned methods")
    parser.add_argument(
        "--history",
        type=int,
        default=None,
        help="history frames (default: the checkpoint's, else 4)",
    )
    parser.add_argument(
        "--future", type=int, default=None, help="future frames (default: the checkpoint's, else 4)"
    )
    parser.add_argument(
        "--grid",
        type=int,
        nargs=3,
        default=None,
        metavar=("X", "Y", "Z"),
        help="frame shape of the dataset (default: the checkpoint's, else 200 200 16)",
    )
    parser.add_argument(
        "--ego-motion",
        action="store_true",
        help="give BEV flow the known future ego motion (as peers given future poses)",
    )
    parser.add_argument("--limit", type=int, default=None, help="evaluate the first N samples")
    parser.add_argument("--batch-size", type=int, default=1, help="samples per batch")
    parser.add_argument("--out", default=None, help="folder for results.json/csv and pictures")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_data_arguments(parser)
    parser.add_argument(
        "--protocol",
        choices=("occworld", "occ3d"),
        default="occworld",
        help="metric protocol: occworld (all voxels; default) or occ3d (mask_camera)",
    )
    parser.add_argument(
        "--ego-box",
        choices=("rotated", "axis-aligned", "reference"),
        default="rotated",
        help="ego box of the collision test: turned to the heading (default), axis-aligned "
        "as in the references, or reference (axis-aligned, shifted in whole cells and clipped "
        "at the border, as UniAD's code rasterises it: for tables compared with theirs)",
    )
    parser.add_argument("--vis", type=int, default=0, metavar="N", help="draw N samples")


def _checkpoint_config(path: str) -> FSFNetConfig:
    """The config stored in a checkpoint; reads only the checkpoint dict (the model is built
    once, by :func:`build_methods`)."""
    from fsfnet.config import FSFNetConfig
    from fsfnet.models import checkpoint as checkpoint_file

    payload = checkpoint_file.read(path)
    try:
        return FSFNetConfig.from_dict(payload["config"])
    except InputError as err:
        raise CheckpointError(f"checkpoint {path} holds an invalid config: {err}") from err


def checkpoint_data_config(path: str) -> dict[str, Any]:
    """``history``, ``future`` and ``grid`` of the data config stored in a checkpoint."""
    data = _checkpoint_config(path).data
    return {"history": data.history, "future": data.future, "grid": data.grid}


def sources_row(args: argparse.Namespace) -> str | None:
    """The BEV-flow method the checkpoint's FSF-Net reads, for the pictures of where it took
    each label from; None without a checkpoint."""
    from fsfnet.evaluate.methods import input_baseline

    if not getattr(args, "checkpoint", None):
        return None
    cfg = _checkpoint_config(args.checkpoint)
    return input_baseline(cfg.data.past_poses, cfg.fusion.bev_motion, cfg.fusion.bev_edge)


def data_settings(args: argparse.Namespace) -> tuple[int, int, tuple[int, int, int]]:
    """(history, future, grid): the flags given, else the checkpoint's, else 4, 4, 200x200x16."""
    defaults: dict[str, Any] = {"history": 4, "future": 4, "grid": tuple(GRID_SHAPE)}
    omitted = [k for k in defaults if getattr(args, k) is None]
    if omitted and getattr(args, "checkpoint", None):
        defaults = checkpoint_data_config(args.checkpoint)
    history, future, grid = (
        defaults[k] if getattr(args, k) is None else getattr(args, k) for k in defaults
    )
    x, y, z = (int(g) for g in grid)
    return int(history), int(future), (x, y, z)


def open_data(args: argparse.Namespace) -> Any:
    """The split's windows; sizes from :func:`data_settings`."""
    from fsfnet.data.occ3d import OccWindows

    history, future, grid = data_settings(args)
    if history < 2 or future < 1:
        raise InputError(f"--history must be >= 2 and --future >= 1, got {history}, {future}")
    return OccWindows(args.data, args.split, history, future, info_file=args.info_file, grid=grid)


def build_methods(args: argparse.Namespace) -> list[Any]:
    """The methods named by ``--method``."""
    from fsfnet.evaluate.methods import build_method

    names = [n.strip() for n in args.method.split(",") if n.strip()]
    if not names:
        raise InputError("--method must name at least one method, e.g. copy,bevflow")
    return [build_method(n, args.checkpoint, args.device, args.ego_motion) for n in names]


def run(args: argparse.Namespace) -> int:
    from fsfnet.evaluate.report import markdown, write_results
    from fsfnet.evaluate.runner import evaluate

    if args.vis < 0:
        raise InputError(f"--vis must be >= 0, got {args.vis}")
    if args.vis and not args.out:
        raise InputError("--vis needs --out DIR to write the pictures into")
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)  # a bad --out fails before the work
    data = open_data(args)
    results = evaluate(
        data,
        build_methods(args),
        args.protocol,
        batch_size=args.batch_size,
        limit=args.limit,
        keep_examples=args.vis if args.out else 0,
        ego_box=args.ego_box,
    )
    sys.stdout.write(markdown(results))
    if args.out:
        source = {
            "data": args.data,
            "split": args.split,
            "info_file": data.info_file,
            "checkpoint": args.checkpoint,
        }
        json_path, csv_path = write_results(results, args.out, source)
        print(f"wrote {json_path} and {csv_path}")
        if args.vis:
            from fsfnet.viz import draw_examples

            paths = draw_examples(results.examples, args.out, bev_input=sources_row(args))
            print(f"wrote {len(paths)} pictures into {args.out}")
    return 0
