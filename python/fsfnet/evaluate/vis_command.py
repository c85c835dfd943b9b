"""``fsfnet vis``: draw history, ground truth and each method's forecast for N samples.

Example::

    fsfnet vis --data DIR --split val --method copy,bevflow --n 4 --out runs/vis
"""

from __future__ import annotations

import argparse

from fsfnet.errors import InputError
from fsfnet.evaluate.command import add_data_arguments, build_methods, open_data, sources_row


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_data_arguments(parser)
    parser.add_argument("--n", type=int, default=4, help="samples to draw (default 4)")
    parser.add_argument("--start", type=int, default=0, help="first sample index (default 0)")
    parser.add_argument("--voxels", type=int, default=1, help="samples with a 3D view (default 1)")


def run(args: argparse.Namespace) -> int:
    from fsfnet.evaluate.runner import evaluate
    from fsfnet.viz import draw_examples

    if args.out is None:
        raise InputError("fsfnet vis needs --out DIR to write the pictures into")
    if args.n < 1 or args.start < 0:
        raise InputError(f"--n must be >= 1 and --start >= 0, got {args.n}, {args.start}")
    data = open_data(args)
    if args.start >= len(data):
        raise InputError(f"--start {args.start} is past the {len(data)} samples of the split")
    chosen = [data[i] for i in range(args.start, min(args.start + args.n, len(data)))]
    results = evaluate(chosen, build_methods(args), keep_examples=len(chosen), progress=False)
    paths = draw_examples(
        results.examples, args.out, voxels=args.voxels, bev_input=sources_row(args)
    )
    for path in paths:
        print(path)
    return 0
