"""``fsfnet demo``: the main job, end to end on the CPU, with no data to download.

1. writes a small synthetic driving dataset into ``OUT/data`` (kept for the next run);
2. trains the ``tiny`` preset through the three stages within a time budget;
3. evaluates Copy-Paste, BEV-Flow, VQ-Mamba and FSF-Net on held-out ``test`` scenes, apart
   from the ``val`` scenes that picked the kept checkpoints;
4. prints the table (Next-1..4, IoU, mIoU), writes ``results.json`` / ``results.csv``, the
   Markdown tables and pictures into ``OUT`` and says where everything is.
"""

from __future__ import annotations

import argparse
import re
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fsfnet.config import FSFNetConfig
    from fsfnet.data.occ3d import OccWindows
    from fsfnet.evaluate.methods import Method
    from fsfnet.evaluate.runner import Results
    from fsfnet.train.trainer import FitResult

METHODS = (
    "copy",
    "bevflow",
    "bevflow-poses",
    "bevflow-instances",
    "bevflow-instances-poses",
    "bevflow-instances-poses-edge",
    "vq-mamba",
    "fsfnet",
)
# Share of the training budget per stage (the rest of --minutes goes to data and evaluation).
# The tokenizer gets the largest share (VQ-Mamba is only as good as its codes); the fusion
# starts at the BEV-flow forecast and needs its ~100 steps to learn where to correct it.
STAGE_SHARES = {"tokenizer": 0.40, "predictor": 0.25, "fusion": 0.35}
TRAIN_SHARE = 0.9  # data (~10 s) and the evaluation (~15 s) take the rest
# A 64 x 64 crop of the 200 x 200 Occ3D grid: small enough to train the three stages on two
# CPU cores in minutes (the models work on any grid divisible by 4).
DEMO_GRID = (64, 64, 16)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the options of ``fsfnet demo``."""
    parser.add_argument("--out", type=Path, default=Path("fsfnet-demo"), help="output folder")
    parser.add_argument(
        "--minutes", type=float, default=10.0, help="wall-clock budget of the whole demo"
    )
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="cpu")
    parser.add_argument("--train-scenes", type=int, default=8, help="synthetic training scenes")
    parser.add_argument(
        "--val-scenes", type=int, default=1, help="synthetic scenes that pick the checkpoints"
    )
    parser.add_argument(
        "--test-scenes", type=int, default=2, help="held-out synthetic scenes of the evaluation"
    )
    parser.add_argument("--frames", type=int, default=30, help="frames per synthetic scene")
    parser.add_argument(
        "--grid",
        type=int,
        nargs=3,
        default=list(DEMO_GRID),
        metavar=("X", "Y", "Z"),
        help="voxel grid, 0.4 m voxels (default 64 64 16: 25.6 m around the ego)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="CPU threads of torch (default 1: two make a step 1.0-1.5x faster on an idle "
        "2-core machine, 2-3x slower when another process holds a core, as torch's threads "
        "wait for each other after every operation)",
    )
    parser.add_argument(
        "--ablation",
        action="store_true",
        help="also train, each for as long as the main fusion and after it, the no-vq fusion "
        "(VQ-Mamba's input held constant) and the fusions on the other motion model and the "
        "other edge of its BEV-flow input (fsfnet-last-pair, the paper's single homography, "
        "beside the tiny preset's per-object flow; fsfnet-free-edge, the paper's band left "
        "free, beside its extended one), and report them beside FSF-Net (adds their time)",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the model and results of an earlier demo in --out (default: refuse; "
        "its synthetic data is reused either way when it matches)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pictures", type=int, default=2, help="samples to draw")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="PART.FIELD=VALUE",
        help="override a field of the tiny preset (repeatable)",
    )


def run(args: argparse.Namespace) -> int:
    """Run the demo; returns the exit status."""
    from fsfnet.errors import InputError

    if not args.minutes > 0:
        raise InputError(f"--minutes must be > 0, got {args.minutes}")
    for name in ("train_scenes", "val_scenes", "test_scenes", "frames", "threads"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    import torch

    from fsfnet.allocator import keep_freed_memory
    from fsfnet.train.distributed import resolve_device

    device = resolve_device(args.device)  # an unavailable device fails now, not after the data
    torch.set_num_threads(args.threads)
    if device.type == "cpu":
        keep_freed_memory()
    started = time.perf_counter()
    budget = args.minutes * 60.0
    out: Path = args.out
    cfg = _config(args)
    # before anything is written
    _check_earlier_run(out, args.overwrite, tuple(ablation_fusions(cfg)))
    out.mkdir(parents=True, exist_ok=True)

    data = _ensure_data(out / "data", cfg.data.grid, args)
    print(f"data: {data} ({time.perf_counter() - started:.0f} s)")

    trained = _train(
        cfg, data, out / "train", args.device, budget - _elapsed(started), budget, args.overwrite
    )
    checkpoint = trained["fusion"].best
    print(f"training done ({time.perf_counter() - started:.0f} s); model: {checkpoint}")
    assert checkpoint is not None
    print(validation_summary(checkpoint))
    print(predictor_summary(out / "train" / "predictor" / "best.pt"))

    ablations: dict[str, Path] = {}
    if args.ablation:
        seconds = STAGE_SHARES["fusion"] * _train_seconds(budget, budget)
        for name, changes in ablation_fusions(cfg).items():
            ablations[name] = _train_variant(
                cfg, data, out / "train" / name, args.device, seconds, args.overwrite, changes
            )
            elapsed = time.perf_counter() - started
            print(f"{name} fusion trained ({elapsed:.0f} s); model: {ablations[name]}")
    results = _evaluate(cfg, data, out, checkpoint, args, ablations)
    print(
        f"\n4D occupancy forecasting on {results.samples} windows of the held-out test scenes "
        f"({results.protocol} protocol: IoU / mIoU in %, mIoU over classes 0..16, "
        "absent classes count 100)"
    )
    print(compact_table(results))
    print(ordering_verdict(results, fusion_input(cfg)))
    print(f"\ndemo finished in {time.perf_counter() - started:.0f} s; everything is in {out}/:")
    print("  results.json, results.csv, results.md   every score (per class, BEV, planning)")
    print("  pictures/                                BEV and 3D pictures of forecasts")
    print("  train/<stage>/best.pt, train/metrics.jsonl   checkpoints and the training log")
    print("  data/                                    the synthetic dataset (Occ3D layout)")
    grid = " ".join(map(str, cfg.data.grid))
    print(
        f"next: fsfnet eval --data {data} --grid {grid} "
        f"--method copy,{fusion_input(cfg)},vq-mamba,fsfnet "
        f"--checkpoint {checkpoint}"
    )
    return 0


def ablation_fusions(cfg: FSFNetConfig) -> dict[str, dict[str, Any]]:
    """The fusions ``--ablation`` trains beside FSF-Net: name -> changes to the fusion config.
    ``no-vq`` is the U-Net on BEV flow alone; the others are FSF-Net on the other motion
    model of its BEV-flow input (``fsfnet-last-pair``, the paper's single homography, for the
    tiny preset's per-object flow; ``fsfnet-instances`` for a single-homography model) and on
    its other edge (``fsfnet-free-edge``, the paper's band left free, for the tiny preset's
    extended one; ``fsfnet-extend-edge`` for a model whose band is free)."""
    motion = "last-pair" if cfg.fusion.bev_motion == "instances" else "instances"
    edge = "free" if cfg.fusion.bev_edge == "extend" else "extend"
    return {
        "no-vq": {"vq_input": False},
        f"fsfnet-{motion}": {"bev_motion": motion},
        f"fsfnet-{edge}-edge": {"bev_edge": edge},
    }


def fusion_input(cfg: FSFNetConfig) -> str:
    """The baseline row that is the BEV-flow forecast FSF-Net of ``cfg`` reads."""
    from fsfnet.evaluate.methods import input_baseline

    return input_baseline(cfg.data.past_poses, cfg.fusion.bev_motion, cfg.fusion.bev_edge)


def _check_earlier_run(out: Path, overwrite: bool, ablation_names: tuple[str, ...]) -> None:
    """Refuse to replace an earlier demo's model or results unless ``overwrite``; with it,
    clear the pictures (the stage folders are emptied by the training, results rewritten)."""
    from fsfnet.errors import InputError
    from fsfnet.train.runner import StageRun, earlier_run

    runs = [StageRun(out / "data", out / "train")]
    runs += [StageRun(out / "data", out / "train" / n, ("fusion",)) for n in ablation_names]
    earlier = [p for p in (out / "results.json",) if p.is_file()]
    earlier += [path for run in runs for path in earlier_run(run)]
    if not earlier:
        return
    if not overwrite:
        raise InputError(
            f"{out} holds an earlier demo's model and results ({earlier[0]}): --overwrite "
            "replaces them (its synthetic data is reused when it matches), or pick another --out"
        )
    pictures = out / "pictures"
    if pictures.is_dir():
        for picture in pictures.glob("*.png"):
            picture.unlink()


def _elapsed(started: float) -> float:
    return time.perf_counter() - started


def _config(args: argparse.Namespace) -> FSFNetConfig:
    import dataclasses

    from fsfnet.config import FSFNetConfig

    tiny = FSFNetConfig.preset("tiny")
    train = tiny.train
    # the budget decides when each stage stops; the epochs only bound it from above
    # validation while training is a progress check and picks the kept checkpoints (every 20
    # steps: the time-limited fusion is shorter than an epoch), on the whole validation
    # scene: on three batches (six windows) a planning head 12.6 % better than constant
    # acceleration was worse on the rest of the scene and on the test scenes; the evaluation
    # comes after
    train = dataclasses.replace(
        train,
        tokenizer=dataclasses.replace(train.tokenizer, epochs=1000),
        predictor=dataclasses.replace(train.predictor, epochs=1000),
        fusion=dataclasses.replace(train.fusion, epochs=1000, val_steps=20),
        val_batches=0,
        seed=args.seed,
    )
    data = dataclasses.replace(tiny.data, grid=tuple(args.grid))  # the preset's other fields
    return dataclasses.replace(tiny, data=data, train=train).override(list(args.overrides))


DATASET_MARKER = "demo-dataset.txt"  # the settings of a complete demo dataset, one line


def dataset_settings(root: Path) -> dict[str, Any]:
    """The settings a demo generated its dataset in ``root`` with: ``grid`` (a tuple) and the
    ints ``train``, ``val``, ``test`` (scene counts), ``frames`` and ``seed``."""
    line = (root / DATASET_MARKER).read_text()
    fields = dict(re.findall(r"(\w+)=(\[[^\]]*\]|\S+)", line))  # grid=[64, 64, 16] train=8 ...
    settings: dict[str, Any] = {
        name: int(fields[name]) for name in ("train", "val", "test", "frames", "seed")
    }
    settings["grid"] = tuple(int(v) for v in re.findall(r"\d+", fields["grid"]))
    return settings


def _ensure_data(root: Path, grid: tuple[int, int, int], args: argparse.Namespace) -> Path:
    """The synthetic dataset in ``root``, generated unless a complete one is already there."""
    from fsfnet.data.synth import generate

    marker = root / DATASET_MARKER
    wanted = (
        f"grid={list(grid)} train={args.train_scenes} val={args.val_scenes} "
        f"test={args.test_scenes} "
        f"frames={args.frames} seed={args.seed}\n"
    )
    if marker.is_file() and marker.read_text() == wanted:
        return root
    print(f"generating a synthetic dataset into {root} ...")
    marker.unlink(missing_ok=True)  # written again only once the dataset is complete
    generate(
        root,
        scenes=args.train_scenes + args.val_scenes + args.test_scenes,
        frames=args.frames,
        seed=args.seed,
        grid=grid,
        split_val=args.val_scenes,
        split_test=args.test_scenes,
        overwrite=True,  # the demo's own folder: a dataset of other settings is replaced whole
    )
    marker.write_text(wanted)
    return root


def _train(
    cfg: FSFNetConfig,
    data: Path,
    out: Path,
    device: str,
    left_s: float,
    budget_s: float,
    overwrite: bool,
) -> dict[str, FitResult]:
    from fsfnet.train.distributed import init_distributed
    from fsfnet.train.runner import StageRun, run_stages

    train_s = _train_seconds(left_s, budget_s)
    limits = {stage: share * train_s for stage, share in STAGE_SHARES.items()}
    ctx = init_distributed(device)
    print(
        "training the tiny preset: "
        + ", ".join(f"{s} {t:.0f} s" for s, t in limits.items())
        + f" on {ctx.device}"
    )
    return run_stages(cfg, StageRun(data, out, overwrite=overwrite, time_limits=limits), ctx)


def _train_seconds(left_s: float, budget_s: float) -> float:
    return max(1.0, min(left_s - 0.08 * budget_s, TRAIN_SHARE * budget_s))


def _train_variant(
    cfg: FSFNetConfig,
    data: Path,
    out: Path,
    device: str,
    seconds: float,
    overwrite: bool,
    fusion_changes: dict[str, Any],
) -> Path:
    """The fusion stage again, from the main run's predictor checkpoint (in ``out.parent``),
    with ``fusion_changes`` to its config; into ``out/fusion``. Returns its best checkpoint."""
    import dataclasses

    from fsfnet.train.distributed import init_distributed
    from fsfnet.train.runner import StageRun, run_stages

    variant = dataclasses.replace(cfg, fusion=dataclasses.replace(cfg.fusion, **fusion_changes))
    run = StageRun(
        data,
        out,
        stages=("fusion",),
        overwrite=overwrite,
        time_limits={"fusion": seconds},
        start=out.parent / "predictor" / "best.pt",
    )
    best = run_stages(variant, run, init_distributed(device))["fusion"].best
    assert best is not None
    return best


def _evaluate(
    cfg: FSFNetConfig,
    data: Path,
    out: Path,
    checkpoint: Path,
    args: argparse.Namespace,
    ablations: dict[str, Path] | None = None,
) -> Results:
    from fsfnet.data.occ3d import OccWindows
    from fsfnet.evaluate import report
    from fsfnet.evaluate.methods import Renamed, build_method
    from fsfnet.evaluate.runner import evaluate

    windows = OccWindows(data, "test", cfg.data.history, cfg.data.future, grid=cfg.data.grid)
    test = EveryOther(windows)
    device = None if args.device == "auto" else args.device
    bev_input = fusion_input(cfg)
    names = METHODS if bev_input in METHODS else (*METHODS, bev_input)
    methods: list[Method] = [build_method(name, str(checkpoint), device) for name in names]
    for name, variant in (ablations or {}).items():
        methods.append(Renamed(name, build_method("fsfnet", str(variant), device)))
    results = evaluate(test, methods, "occworld", batch_size=2, keep_examples=args.pictures)
    source = {
        "data": data,
        "split": "test",
        "info_file": windows.info_file,
        "checkpoint": checkpoint,
    }
    report.write_results(results, out, source)
    (out / "results.md").write_text(report.markdown(results))
    if args.pictures:
        from fsfnet import viz

        viz.draw_examples(results.examples, out / "pictures", bev_input=bev_input)
    return results


class EveryOther:
    """Every second window of a split: sliding windows overlap by all but one frame, so this
    halves the evaluation time and keeps the scenes' variety."""

    def __init__(self, windows: OccWindows) -> None:
        self.windows = windows

    def __len__(self) -> int:
        return (len(self.windows) + 1) // 2

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not 0 <= index < len(self):
            raise IndexError(index)
        return self.windows[2 * index]


def compact_table(results: Results) -> str:
    """Markdown rows method x (IoU, mIoU at Next-1..F), the demo's headline table."""
    from fsfnet.evaluate.methods import display_name

    horizons = range(1, results.future + 1)
    head = ["Method"] + [f"Next-{h} IoU" for h in horizons] + [f"Next-{h} mIoU" for h in horizons]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, report in results.methods.items():
        ious = [f"{h.iou:.2f}" for h in report.horizons]
        mious = [f"{h.miou:.2f}" for h in report.horizons]
        lines.append("| " + " | ".join([display_name(name), *ious, *mious]) + " |")
    return "\n".join(lines)


def validation_summary(checkpoint: Path) -> str:
    """What the kept fusion checkpoint scored on the validation batches while training, and
    whether it beat its inputs there (said plainly when it did not)."""
    from fsfnet.train.checkpoint import load_checkpoint

    payload = load_checkpoint(checkpoint)
    metrics, step = payload["metrics"], payload["step"]
    if not {"miou", "bevflow_miou", "vq_miou"} <= metrics.keys():
        return "validation: no fusion metrics in the checkpoint"
    fused, bev, vq = metrics["miou"], metrics["bevflow_miou"], metrics["vq_miou"]
    line = (
        f"validation (mean over horizons) of the kept fusion checkpoint (step {step}): "
        f"FSF-Net mIoU {fused:.2f}, its BEV-flow input {bev:.2f}, VQ-Mamba {vq:.2f}"
    )
    if step == 0 or fused <= bev:
        line += (
            "\nnote: the trained fusion did not beat BEV flow on validation (by more than "
            "train.fusion.keep_margin) within the budget; the kept FSF-Net is the untrained "
            "fusion, which forecasts what BEV flow does"
            if step == 0
            else "\nnote: the kept fusion is not better than BEV flow on validation"
        )
    return line


def predictor_summary(checkpoint: Path) -> str:
    """The kept predictor's validation code accuracy beside the accuracy of repeating the last
    history frame's codes (the bar a predictor has to clear to have learnt anything)."""
    from fsfnet.train.checkpoint import load_checkpoint

    metrics = load_checkpoint(checkpoint)["metrics"]
    if not {"code_accuracy", "repeat_code_accuracy"} <= metrics.keys():
        return "predictor: no code accuracy in the checkpoint"
    learned, repeat = metrics["code_accuracy"], metrics["repeat_code_accuracy"]
    line = (
        f"predictor (validation): code accuracy {learned:.3f}, repeating the last history "
        f"frame's codes {repeat:.3f}"
    )
    if learned <= repeat:
        line += " (the predictor does not beat repeating its input yet)"
    return line


def ordering_verdict(results: Results, bev: str = "bevflow") -> str:
    """One line: is FSF-Net above both of its coarse forecasts in mIoU at every horizon?
    ``bev`` names the BEV-flow row FSF-Net reads (:func:`fusion_input`; for a model with
    ``data.past_poses`` the paper's BEV flow would flatter it)."""
    methods = results.methods
    if not {"fsfnet", bev, "vq-mamba"} <= methods.keys():
        return ""
    margins = [
        f.miou - max(b.miou, v.miou)
        for f, b, v in zip(
            methods["fsfnet"].horizons,
            methods[bev].horizons,
            methods["vq-mamba"].horizons,
            strict=True,
        )
    ]
    met = all(m > 0 for m in margins)
    shown = ", ".join(f"{m:+.2f}" for m in margins)
    from fsfnet.evaluate.methods import display_name

    name = display_name(bev)
    return (
        f"FSF-Net mIoU minus the better of its inputs {name} and VQ-Mamba, "
        f"Next-1..{len(margins)}: {shown} "
        f"({'above both at every horizon' if met else 'NOT above both at every horizon'})"
    )
