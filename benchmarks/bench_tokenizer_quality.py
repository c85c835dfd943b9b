"""Tiny VQ-Mamba quality in a fixed CPU budget: tokenizer reconstruction and predictor forecast.

    python benchmarks/bench_tokenizer_quality.py                       # 180 s + 90 s, 2 threads
    python benchmarks/bench_tokenizer_quality.py --tokenizer-s 60 --predictor-s 0
    python benchmarks/bench_tokenizer_quality.py --steps 100 --set tokenizer.ce_balance=0.5

Trains the ``tiny`` tokenizer (AdamW, linear warm-up then cosine over the time budget,
gradient clipping; as the training engine does) on the windows of a synthetic dataset with
the demo's layout (64 x 64 x 16 grid, 8 + 2 scenes of 30 frames, windows of 4 + 4 frames,
batch 2), then reports on the val frames, with :class:`fsfnet.metrics.OccupancyMetrics`:

- reconstruction IoU / mIoU of every frame against copying the previous frame;
- codebook perplexity and live codes on the val frames, training steps per second;
- with ``--predictor-s`` > 0: the tiny predictor trained on the frozen tokenizer's codes, its
  decoded forecast (Next-1..4) against decoding the last history frame's codes for every
  future frame ("copy codes") and against copying the last history frame's labels.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from fsfnet.data.occ3d import OccWindows
from fsfnet.metrics import OccupancyMetrics
from fsfnet.models.predictor import Predictor, PredictorConfig
from fsfnet.models.tokenizer import Tokenizer, TokenizerConfig

GRID = (64, 64, 16)
HISTORY = FUTURE = 4


def dataset(root: Path, seed: int) -> Path:
    """The demo-like synthetic dataset in ``root`` (generated once, then reused)."""
    from fsfnet.data.synth import generate

    marker = root / "bench-dataset.txt"
    wanted = f"grid={list(GRID)} scenes=10 val=2 frames=30 seed={seed}\n"
    if not (marker.is_file() and marker.read_text() == wanted):
        generate(root, scenes=10, frames=30, seed=seed, grid=GRID, split_val=2, progress=False)
        marker.write_text(wanted)
    return root


def windows(root: Path, split: str) -> torch.Tensor:
    """All windows of ``split`` as int64 ``(n, H + F, x, y, z)`` (cached as uint8 in ``root``)."""
    cache = root / f"bench-windows-{split}.npy"
    if not cache.is_file():
        data = OccWindows(root, split, HISTORY, FUTURE, grid=GRID)
        frames = [
            np.concatenate([w["history"], w["future"]])
            for w in map(data.__getitem__, range(len(data)))
        ]
        np.save(cache, np.stack(frames))
    return torch.from_numpy(np.load(cache)).long()


def schedule(progress: float, step: int, warmup: int) -> float:
    """Learning-rate factor: linear warm-up over steps, then cosine over ``progress`` (0..1)."""
    if step < warmup:
        return (step + 1) / warmup
    return 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def fit(
    model: torch.nn.Module, batches, budget: float, lr: float, warmup: int, max_steps: int = 0
) -> tuple[int, float]:
    """Train ``model`` (returns ``(output, losses)``) for ``budget`` seconds or ``max_steps``
    steps (0: no limit; the schedule then follows the steps), whichever ends first; returns
    ``(steps, seconds)``."""
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=0.01)
    model.train()
    step, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < budget and (not max_steps or step < max_steps):
        progress = step / max_steps if max_steps else elapsed / budget
        for group in optimizer.param_groups:
            group["lr"] = lr * schedule(progress, step, warmup)
        _, losses = model(*next(batches))
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()
        step += 1
        if step % 25 == 0:
            logs = {k: round(float(v), 3) for k, v in losses.items() if k != "loss"}
            print(f"  step {step} {elapsed:.0f}s loss {float(losses['loss'].detach()):.3f} {logs}")
    return step, time.perf_counter() - start


def random_batches(data: torch.Tensor, batch: int, seed: int, *extra: torch.Tensor):
    gen = torch.Generator().manual_seed(seed)
    while True:
        pick = torch.randint(len(data), (batch,), generator=gen)
        yield (data[pick], *(e[pick] for e in extra))


def score(pred: torch.Tensor, truth: torch.Tensor, horizons: int) -> tuple[float, float]:
    """Mean IoU / mIoU over horizons of uint8-able label volumes ``(n, F, x, y, z)``."""
    metrics = OccupancyMetrics(horizons=horizons)
    metrics.update(pred.to(torch.uint8), truth.to(torch.uint8))
    report = metrics.compute()
    return (
        float(np.mean([h.iou for h in report.horizons])),
        float(np.mean([h.miou for h in report.horizons])),
    )


@torch.no_grad()
def reconstruct(tokenizer: Tokenizer, val: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(labels, codes) of the val windows, 2 windows at a time."""
    tokenizer.eval()
    labels, codes = [], []
    for chunk in val.split(2):
        c = tokenizer.encode(chunk)
        codes.append(c)
        labels.append(tokenizer.decode(c).argmax(2))
    return torch.cat(labels), torch.cat(codes)


def perplexity(codes: torch.Tensor, num_codes: int) -> tuple[float, int]:
    counts = torch.bincount(codes.reshape(-1), minlength=num_codes).float()
    probs = counts / counts.sum()
    return float(torch.exp(-(probs * probs.clamp(min=1e-12).log()).sum())), int((counts > 0).sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=Path("/tmp/fsfnet-bench-tokq"))
    parser.add_argument("--tokenizer-s", type=float, default=180.0)
    parser.add_argument("--predictor-s", type=float, default=90.0)
    parser.add_argument("--steps", type=int, default=0, help="tokenizer step cap (0: none)")
    parser.add_argument("--lr", type=float, default=1e-2, help="tokenizer peak lr")
    parser.add_argument("--predictor-lr", type=float, default=2e-3)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2, help="1 when the machine is shared")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--set", dest="sets", action="append", default=[], metavar="tokenizer|predictor.F=V"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    tok_cfg, pred_cfg = TokenizerConfig.tiny(), PredictorConfig.tiny()
    for item in args.sets:
        key, _, raw = item.partition("=")
        part, _, name = key.partition(".")
        value = json.loads(raw)
        value = tuple(value) if isinstance(value, list) else value
        if part == "tokenizer":
            tok_cfg = dataclasses.replace(tok_cfg, **{name: value})
        else:
            pred_cfg = dataclasses.replace(pred_cfg, **{name: value})
    root = dataset(args.data, args.seed)
    train, val = windows(root, "train"), windows(root, "val")[::2]
    print(f"train windows {tuple(train.shape)}, val windows {tuple(val.shape)}")
    print(f"tokenizer {tok_cfg}")

    tokenizer = Tokenizer(tok_cfg, height=GRID[2])
    steps, seconds = fit(
        tokenizer,
        random_batches(train, args.batch, args.seed),
        args.tokenizer_s,
        args.lr,
        args.warmup,
        args.steps,
    )
    recon, codes = reconstruct(tokenizer, val)
    flat = val.flatten(0, 1)[:, None]  # (n t, 1, x, y, z)
    iou, miou = score(recon.flatten(0, 1)[:, None], flat, 1)
    copy_iou, copy_miou = score(
        val[:, :-1].flatten(0, 1)[:, None], val[:, 1:].flatten(0, 1)[:, None], 1
    )
    ppl, live = perplexity(codes, tok_cfg.num_codes)
    print("\n| tokenizer | IoU | mIoU | perplexity | live codes | steps | steps/s |")
    print("|---|---|---|---|---|---|---|")
    speed = steps / seconds
    print(
        f"| reconstruction | {iou:.1f} | {miou:.1f} | {ppl:.0f} | {live} | {steps} | {speed:.2f} |"
    )
    print(f"| copy previous frame | {copy_iou:.1f} | {copy_miou:.1f} | | | | |")
    if args.predictor_s <= 0:
        return

    # the paper's form of the predictor (raw history codes, code loss only): the demo's
    # ego-aligned predictor and voxel loss train in `fsfnet demo` and bench_train.py
    pred_cfg = dataclasses.replace(pred_cfg, ego_align=False, voxel_loss=0.0)
    predictor = Predictor(
        pred_cfg,
        num_codes=tok_cfg.num_codes,
        code_dim=tok_cfg.code_dim,
        history=HISTORY,
        future=FUTURE,
    )
    predictor.init_embeddings(tokenizer.quantizer.codebook.detach())
    with torch.no_grad():
        train_codes = torch.cat([tokenizer.encode(chunk) for chunk in train.split(4)])
    pred_steps, pred_seconds = fit(
        predictor,
        random_batches(train_codes[:, :HISTORY], args.batch, args.seed, train_codes[:, HISTORY:]),
        args.predictor_s,
        args.predictor_lr,
        args.warmup,
    )
    predictor.eval()
    history_codes, future_codes = codes[:, :HISTORY], codes[:, HISTORY:]
    with torch.no_grad():
        forecast = predictor.predict(history_codes)
        copied = history_codes[:, -1:].expand_as(future_codes).contiguous()
        decoded = tokenizer.decode(forecast).argmax(2)
        decoded_copy = tokenizer.decode(copied).argmax(2)
    truth = val[:, HISTORY:]
    rows = {
        "predictor (decoded)": (decoded, float((forecast == future_codes).float().mean())),
        "copy last codes (decoded)": (decoded_copy, float((copied == future_codes).float().mean())),
        "copy last frame (labels)": (val[:, HISTORY - 1 : HISTORY].expand_as(truth), float("nan")),
    }
    print(f"\npredictor: {pred_steps} steps, {pred_steps / pred_seconds:.2f} steps/s")
    print("| forecast (Next-1..4 mean) | IoU | mIoU | code accuracy |")
    print("|---|---|---|---|")
    for name, (labels, accuracy) in rows.items():
        f_iou, f_miou = score(labels, truth, FUTURE)
        print(f"| {name} | {f_iou:.1f} | {f_miou:.1f} | {accuracy:.3f} |")


if __name__ == "__main__":
    main()
