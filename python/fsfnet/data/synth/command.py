"""``fsfnet synth``: write a synthetic driving dataset in the Occ3D-nuScenes layout."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from fsfnet.errors import InputError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output folder (gts/ and info pickles)")
    parser.add_argument("--scenes", type=int, default=10, help="number of scenes (default 10)")
    parser.add_argument(
        "--frames", type=int, default=40, help="frames per scene, 0.5 s apart (default 40)"
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument(
        "--grid",
        type=int,
        nargs=3,
        metavar=("X", "Y", "Z"),
        default=(200, 200, 16),
        help="frame shape (default 200 200 16)",
    )
    parser.add_argument(
        "--split-val",
        type=int,
        default=None,
        metavar="K",
        help="the K scenes before the test ones form the val split (default: a fifth)",
    )
    parser.add_argument(
        "--split-test",
        type=int,
        default=0,
        metavar="K",
        help="the last K scenes form a test split, apart from val (default: none)",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an earlier synthetic dataset in --out whole (default: refuse)",
    )
    knobs = parser.add_argument_group(
        "imperfections and traffic (defaults: the realistic, hard setting)"
    )
    knobs.add_argument(
        "--border-noise",
        type=float,
        default=None,
        help="chance a voxel on a class border takes its neighbour's label",
    )
    knobs.add_argument(
        "--flicker", type=float, default=None, help="chance a small object is missing from a frame"
    )
    knobs.add_argument(
        "--holes",
        type=float,
        default=None,
        help="fraction of the world in blobs the sensors never return",
    )
    knobs.add_argument(
        "--no-occlusion", action="store_true", help="keep the regions no sensor ever saw"
    )
    knobs.add_argument("--density", type=float, default=None, help="traffic density multiplier")
    knobs.add_argument(
        "--roughness", type=float, default=None, help="share of the ground one voxel higher"
    )
    knobs.add_argument(
        "--hills", type=float, default=None, help="ground elevation amplitude in metres"
    )
    knobs.add_argument(
        "--pose-jitter", type=float, default=None, help="ego pitch/roll noise in degrees"
    )
    knobs.add_argument(
        "--clean",
        action="store_true",
        help="no imperfections at all (an easy dataset for debugging)",
    )
    parser.add_argument(
        "--stats", action="store_true", help="print the class distribution and Copy-Paste scores"
    )


def knobs_from(args: argparse.Namespace) -> dict[str, Any]:
    """The SynthConfig overrides a command line asks for."""
    knobs: dict[str, Any] = {}
    if args.clean:
        knobs.update(
            border_noise=0.0,
            flicker=0.0,
            holes=0.0,
            occlusion=False,
            pose_jitter_deg=0.0,
            hills=0.0,
            roughness=0.0,
        )
    named = {
        "border_noise": args.border_noise,
        "flicker": args.flicker,
        "holes": args.holes,
        "density": args.density,
        "hills": args.hills,
        "roughness": args.roughness,
        "pose_jitter_deg": args.pose_jitter,
    }
    knobs.update({key: value for key, value in named.items() if value is not None})
    if args.no_occlusion:
        knobs["occlusion"] = False
    return knobs


def run(args: argparse.Namespace) -> int:
    from fsfnet.data.synth.writer import generate, split_sizes

    if args.scenes < 1 or args.frames < 1:
        raise InputError(f"--scenes and --frames must be >= 1, got {args.scenes}, {args.frames}")
    out = generate(
        args.out,
        args.scenes,
        args.frames,
        args.seed,
        grid=tuple(args.grid),
        split_val=args.split_val,
        split_test=args.split_test,
        overwrite=args.overwrite,
        **knobs_from(args),
    )
    print(f"wrote {args.scenes} scenes x {args.frames} frames to {out}")
    counts = split_sizes(args.scenes, args.split_val, args.split_test)
    sizes = dict(zip(("train", "val"), counts[:2], strict=True))
    for split, size in sizes.items():
        if size == 0:
            print(
                f"fsfnet synth: warning: split {split!r} has no scenes "
                f"(--scenes {args.scenes}, --split-val {args.split_val}); "
                "reading it will fail",
                file=sys.stderr,
            )
    if args.stats:
        print_stats(out, tuple(args.grid))
    return 0


def print_stats(root: object, grid: tuple[int, int, int]) -> None:
    """Class distribution against real Occ3D and Copy-Paste at Next-1 on each split."""
    from pathlib import Path

    from fsfnet.data.occ3d import find_info_file, info_file_name, load_labels, read_scenes
    from fsfnet.data.synth.stats import (
        COPY_PASTE_PROTOCOL,
        copy_last_scores,
        label_counts,
        tv_distance,
    )

    root = Path(str(root))
    splits = ["train", "val"] + (["test"] if (root / info_file_name("test")).is_file() else [])
    for split in splits:
        scenes = read_scenes(find_info_file(root, split), root / "gts")
        if not scenes:
            print(f"{split}: no scenes")
            continue
        frames = [
            [load_labels(f.path, grid, ("semantics",))["semantics"] for f in s.frames]
            for s in scenes
        ]
        counts = label_counts(f for scene in frames for f in scene)
        pairs = [(scene[t], scene[t + 1]) for scene in frames for t in range(len(scene) - 1)]
        free = counts[-1] / max(counts.sum(), 1)
        if pairs:
            iou, miou = copy_last_scores(pairs)
            copy_paste = (
                f"Copy-Paste Next-1 IoU {iou:.1f} mIoU {miou:.1f} "
                f"({COPY_PASTE_PROTOCOL} protocol, all voxels)"
            )
        else:
            copy_paste = "Copy-Paste Next-1 n/a (one frame per scene)"
        print(
            f"{split}: {len(scenes)} scenes, free {100 * free:.1f} %, "
            f"class TV distance to Occ3D {tv_distance(counts):.3f}, {copy_paste}"
        )
