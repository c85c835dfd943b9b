"""The ``fsfnet`` command line.

Each subcommand lives in its own module, which provides ``add_arguments(parser)`` and
``run(args) -> int``; heavy imports (torch) happen inside ``run`` so ``--help`` is fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from fsfnet.errors import FsfnetError

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("fsfnet.demo", "synthesise data, train the tiny model, evaluate and draw (main job)"),
    "synth": ("fsfnet.data.synth.command", "write a synthetic driving dataset (Occ3D layout)"),
    "train": ("fsfnet.train.command", "train FSF-Net stage by stage"),
    "eval": ("fsfnet.evaluate.command", "evaluate forecasting methods on a dataset split"),
    "vis": ("fsfnet.evaluate.vis_command", "draw history, ground truth and forecasts"),
}


def build_parser() -> argparse.ArgumentParser:
    from fsfnet import __version__

    parser = argparse.ArgumentParser(prog="fsfnet", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"fsfnet {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module_name, help_text) in COMMANDS.items():
        module = importlib.import_module(module_name)
        command = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(command)
        command.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except FsfnetError as err:
        print(f"fsfnet {args.command}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        where = f" {err.filename}" if err.filename else ""
        print(
            f"fsfnet {args.command}: error: cannot use{where}: {err.strerror or err}",
            file=sys.stderr,
        )
        return 2
    except KeyboardInterrupt:
        print(f"fsfnet {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
