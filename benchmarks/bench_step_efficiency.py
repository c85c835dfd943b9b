"""How much of the CPU's matrix speed each learned part uses (not a test; prints a report).

For every training stage (one optimizer step, forward + backward, the stage's own inputs as
the trainer builds them) and for inference (``FSFNet.forecast`` on one sequence), at the
demo's shapes (``tiny``, 64 x 64 x 16) and at the paper's (``paper``, 200 x 200 x 16):
milliseconds, GFLOP counted by ``torch.utils.flop_counter.FlopCounterMode`` (matrix products
and convolutions; element-wise work is not counted), and the resulting GFLOP/s as a share of
single-thread float32 ``torch.mm`` at 512 x 512 measured in the same process, the speed the
machine reaches on the arithmetic that dominates these models. Beside each step, the same
for the stage's convolution and linear calls alone, at the shapes the step gives them: the
share the step could reach if everything around those calls were free.

Usage::

    python benchmarks/bench_step_efficiency.py                 # tiny and paper (~5 min)
    python benchmarks/bench_step_efficiency.py --presets tiny
    python benchmarks/bench_step_efficiency.py --presets tiny --scan loop fused  # before/after
    python benchmarks/bench_step_efficiency.py --presets tiny --malloc default  # glibc as is

The process's allocator is set as ``fsfnet train`` and ``fsfnet demo`` set it
(:func:`fsfnet.allocator.keep_freed_memory`) unless ``--malloc default``.
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Callable
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from bench_train import _median_seconds
from fsfnet.config import FSFNetConfig
from fsfnet.models.fsfnet import FSFNet
from fsfnet.train.trainer import adamw

GRIDS = {"tiny": (64, 64, 16), "paper": (200, 200, 16)}
STAGES = ("tokenizer", "predictor", "fusion")


def small_dataset(folder: Path, preset: str) -> Path:
    """Two synthetic scenes of 9 frames at the preset's grid (one for validation)."""
    from fsfnet.data.synth import generate

    grid = GRIDS[preset]
    return generate(folder, scenes=2, frames=9, seed=0, grid=grid, split_val=1, progress=False)


def sgemm_gflops(size: int = 512, repeats: int = 20) -> float:
    a, b = torch.randn(size, size), torch.randn(size, size)
    seconds = _median_seconds(lambda: torch.mm(a, b), repeats)
    return 2 * size**3 / seconds / 1e9


def _flops(function: Callable[[], object]) -> float:
    counter = FlopCounterMode(display=False)
    with counter:
        function()
    return counter.get_total_flops() / 1e9


def measure(preset: str, data: Path, repeats: int, peak: float, scan: str) -> list[tuple[str, ...]]:
    from fsfnet.data.loader import collate
    from fsfnet.data.occ3d import OccWindows
    from fsfnet.train.stages import STAGE_TYPES

    grid = GRIDS[preset]
    cfg = FSFNetConfig.preset(preset).override(
        [
            f"data.grid={list(grid)}",
            f"tokenizer.scan_method={scan}",
            f"predictor.scan_method={scan}",
        ]
    )
    model = FSFNet(cfg)
    windows = OccWindows(data, "train", grid=grid)
    batch = collate([windows[i] for i in range(cfg.train.batch_size)])
    rows = []
    for name in STAGES:
        stage = STAGE_TYPES[name](model, torch.device("cpu"))
        module = stage.module.train()
        params = [p for p in module.parameters() if p.requires_grad]
        optimizer = adamw([{"params": params}], 1e-5)
        inputs = stage.inputs(batch)  # fills the stage's caches, as after the first epoch

        def step(module=module, optimizer=optimizer, stage=stage) -> None:
            _, losses = module(**stage.inputs(batch))
            optimizer.zero_grad()
            losses["loss"].backward()
            optimizer.step()

        seconds = _median_seconds(step, repeats)
        gflop = _flops(step)
        rows.append(
            _row(preset, f"train {name} (batch {cfg.train.batch_size})", seconds, gflop, peak)
        )
        rows.append(_layers_alone(preset, name, module, inputs, repeats, peak))
        del inputs
    rows.append(_unet_alone(preset, model, cfg, repeats, peak))
    model.eval()
    history = windows[0]["history"]
    # the path the model runs: the window's past ego motion when it reads the poses
    past = windows[0]["rel_motion"][: len(history) - 1] if cfg.data.past_poses else None
    seconds = _median_seconds(lambda: model.forecast(history, past_motion=past), repeats)
    gflop = _flops(lambda: model.forecast(history, past_motion=past))
    rows.append(_row(preset, "FSFNet.forecast (1 sequence)", seconds, gflop, peak))
    return rows


LAYERS = (torch.nn.Conv1d, torch.nn.Conv2d, torch.nn.ConvTranspose2d, torch.nn.Linear)


def _layers_alone(
    preset: str,
    name: str,
    module: torch.nn.Module,
    inputs: dict[str, object],
    repeats: int,
    peak: float,
) -> tuple[str, ...]:
    """A stage's convolutions and linear layers alone, each forward + backward on the input
    one step gives it (its input's gradient only where the step needs it): what the step's
    counted FLOPs cost with nothing around them, a bound on the step's share of sgemm speed
    while the layers keep their shapes."""
    seen: list[tuple[torch.nn.Module, torch.Tensor, torch.Tensor]] = []

    def keep(layer: torch.nn.Module, args: tuple[torch.Tensor, ...], out: torch.Tensor) -> None:
        x = args[0]
        seen.append((layer, x.detach().clone().requires_grad_(x.requires_grad), out.detach()))

    hooks = [m.register_forward_hook(keep) for m in module.modules() if isinstance(m, LAYERS)]
    try:
        module(**inputs)
    finally:
        for hook in hooks:
            hook.remove()
    grads = [torch.randn_like(out) for _, _, out in seen]

    def step() -> None:
        for (layer, x, _), grad in zip(seen, grads, strict=True):
            out = layer(x)
            if out.requires_grad:  # a frozen layer on an input that needs no gradient: forward
                out.backward(grad)

    seconds = _median_seconds(step, repeats)
    what = f"{name}: its {len(seen)} conv and linear calls alone"
    return _row(preset, what, seconds, _flops(step), peak)


def _unet_alone(
    preset: str, model: FSFNet, cfg: FSFNetConfig, repeats: int, peak: float
) -> tuple[str, ...]:
    """The fusion's U-Net alone, forward + backward on the maps of one batch (a baseline for
    the fusion step: what its convolutions cost without the per-voxel work around them)."""
    fusion = model.fusion
    x, y, _ = cfg.data.grid
    maps = cfg.train.batch_size * cfg.data.future
    first = fusion.unet.stem.layers[0]
    assert isinstance(first, torch.nn.Conv2d)
    inputs = torch.randn(maps, first.in_channels, x, y)  # (N, Z * D + Q, X, Y), as folded
    bias = fusion.horizon_embed(torch.arange(cfg.data.future).repeat(cfg.train.batch_size))

    def step() -> None:
        fusion.unet(inputs, bias.detach()).sum().backward()

    seconds = _median_seconds(step, repeats)
    return _row(preset, f"fusion U-Net alone ({maps} maps)", seconds, _flops(step), peak)


def _row(preset: str, what: str, seconds: float, gflop: float, peak: float) -> tuple[str, ...]:
    rate = gflop / seconds
    return (
        preset,
        what,
        f"{seconds * 1e3:.0f}",
        f"{gflop:.2f}",
        f"{rate:.1f}",
        f"{rate / peak:.1%}",
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "paper"], choices=list(GRIDS))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--scan",
        nargs="+",
        default=["auto"],
        help="selective-scan forms to compare (auto, loop, fused, ...), each a set of rows",
    )
    parser.add_argument(
        "--malloc",
        choices=["keep", "default"],
        default="keep",
        help="keep: the training commands' allocator setting; default: glibc's own",
    )
    args = parser.parse_args()
    if args.malloc == "keep":
        from fsfnet.allocator import keep_freed_memory

        keep_freed_memory()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    peak = sgemm_gflops()
    rows = []
    with tempfile.TemporaryDirectory(prefix="fsfnet-bench-steps-") as tmp:
        for preset in args.presets:
            data = small_dataset(Path(tmp) / preset, preset)
            for scan in args.scan:
                rows += [
                    (row[0], f"{row[1]}, scan {scan}", *row[2:])
                    for row in measure(preset, data, args.repeats, peak, scan)
                ]
    print(
        f"\nsingle-thread float32 torch.mm 512 x 512: {peak:.1f} GFLOP/s "
        f"({args.threads} torch thread(s) for the rows, allocator: {args.malloc})\n"
    )
    print("| preset | what | ms | GFLOP | GFLOP/s | share of sgemm |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
