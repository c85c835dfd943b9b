"""Where a learned forecast can still gain over the BEV flow FSF-Net reads: an error budget.

On a demo's held-out test scenes (every other window, as the demo scores them), beside the
BEV-flow forecasts a vehicle can make (the ego motion extrapolated from its past poses, one
homography or per object) it scores the same forecasts given what no forecaster has: the true
future ego motion. The gaps say what each error source costs: the ego's unknown future
motion (true against extrapolated) and the movers (per object against one homography). With
the demo's checkpoint it adds VQ-Mamba, FSF-Net and an oracle of the two inputs (each voxel
takes VQ-Mamba's label where that is right, else BEV flow's: the best a per-voxel gate could
do) and the decoded true future codes (the best a code predictor could do with this
tokenizer), every score split into the band entering the grid and the rest (as
``bench_unseen.py``), the IoU per class of the input, VQ-Mamba and that ceiling, and, in
the columns BEV flow saw and in the band, who is right where the two inputs disagree, by
VQ-Mamba's confidence: where BEV flow is right more often at every confidence, VQ-Mamba
carries nothing there a gate could use. A model whose BEV flow extends
the band from the grid's edge (``fusion.bev_edge``) is scored against that input as well.

Last, the budget up to the truth's own noise: the demo's test scenes are generated again with
their label noise off (``border_noise`` and ``flicker`` 0; the same seed gives the same town,
traffic and poses), and the input is scored when made from the noiseless history (what the
history's noise costs it) and with the noiseless truth pasted into the columns that hold a
mover (in the truth or the input) or into all other columns, beside the noiseless truth
itself, the best any forecast can score against the noisy one. What a paste gains is what a
perfect forecast of that part would, short of predicting the noise.

    python benchmarks/bench_headroom.py --demo fsfnet-demo        # after `fsfnet demo`
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench_unseen import markdown, score
from fsfnet.data.occ3d import OccWindows
from fsfnet.data.synth import generate
from fsfnet.demo import dataset_settings
from fsfnet.ego_motion import past_ego_motion
from fsfnet.evaluate.methods import (
    BEVFlow,
    Method,
    Prediction,
    build_method,
    display_name,
    input_baseline,
)
from fsfnet.labels import MOVABLE_CLASSES
from fsfnet.models.fsfnet import FSFNet

CONFIDENCE_BINS = (0.0, 0.5, 0.7, 0.9, 1.0)


class InputOracle:
    """Per voxel VQ-Mamba's label where it is right, else the BEV-flow input's: reads the
    ground truth, so it is an upper bound of any gate between the two, not a forecast."""

    name = "oracle of the two inputs"

    def __init__(self, model: FSFNet) -> None:
        self.model = model

    def predict(self, batch: dict[str, Any]) -> Prediction:
        bev, probs, _ = _inputs(self.model, batch)
        vq = probs.argmax(1)
        return Prediction(labels=np.where(vq == batch["future"][0], vq, bev)[None])


class TokenizerCeiling:
    """VQ-Mamba's forecast were its predictor perfect: the true future frames' codes (in the
    context the predictor is trained to forecast them in), decoded. Reads the ground truth:
    the ceiling of any code predictor with this tokenizer, not a forecast."""

    name = "true future codes, decoded"

    def __init__(self, model: FSFNet) -> None:
        self.model = model

    def predict(self, batch: dict[str, Any]) -> Prediction:
        cfg = self.model.cfg
        past = past_ego_motion(batch, cfg.data.history) if cfg.data.past_poses else None
        history, future = (torch.from_numpy(batch[k]).long() for k in ("history", "future"))
        with torch.no_grad():
            _, codes = self.model.vq.target_codes(history, future, past)
            labels = self.model.vq.tokenizer.decode(codes).argmax(2)
        return Prediction(labels=labels.to(torch.uint8).numpy())


def _inputs(model: FSFNet, batch: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """FSF-Net's two inputs of one window: BEV labels (F, X, Y, Z), VQ-Mamba's probabilities
    (F, C, X, Y, Z) and where the warp saw inside the grid (F, X, Y)."""
    past = past_ego_motion(batch, model.cfg.data.history) if model.cfg.data.past_poses else None
    history = batch["history"].astype(np.uint8)
    with torch.no_grad():
        probs, quality = model.vq_forecast_with_quality(torch.from_numpy(history).long(), past)
    bev = model.bev_forecast(history, None, past)[0]
    if quality is None:
        covered = np.ones(bev.shape[:3], dtype=bool)
    else:
        covered = quality[0, :, 0].numpy() > 0.5
    return bev, probs[0].numpy(), covered


def disagreements(model: FSFNet, windows: Any) -> dict[str, str]:
    """Where VQ-Mamba's label differs from the BEV input's, in the columns the warp saw and in
    the band entering the grid: how often each (and FSF-Net) is right, per horizon and
    VQ-Mamba confidence bin; a markdown table per part."""
    bins = len(CONFIDENCE_BINS) - 1
    # part (covered, band) x horizon x bin x (voxels, VQ right, BEV right, FSF right)
    counts = np.zeros((2, model.cfg.data.future, bins, 4))
    for index in range(0, len(windows), 2):
        batch = {k: v[None] for k, v in windows[index].items() if isinstance(v, np.ndarray)}
        bev, probs, covered = _inputs(model, batch)
        past = past_ego_motion(batch, model.cfg.data.history) if model.cfg.data.past_poses else None
        fused = model.forecast(batch["history"][0], past_motion=None if past is None else past[0])
        vq, confidence, future = probs.argmax(1), probs.max(1), batch["future"][0]
        which = np.clip(np.digitize(confidence, CONFIDENCE_BINS) - 1, 0, bins - 1)
        for part, seen in enumerate((covered, ~covered)):
            differ = seen[..., None] & (vq != bev)  # (F, X, Y, Z)
            for h in range(counts.shape[1]):
                for b in range(bins):
                    pick = differ[h] & (which[h] == b)
                    right = [(x[h][pick] == future[h][pick]).sum() for x in (vq, bev, fused)]
                    counts[part, h, b] += [pick.sum(), *right]
    tables = {}
    for part, name in enumerate(("covered", "band")):
        lines = [
            "| Next | VQ-Mamba confidence | voxels | VQ-Mamba right | BEV flow right | "
            "FSF-Net right |",
            "|---|---|---|---|---|---|",
        ]
        for h in range(counts.shape[1]):
            for b in range(bins):
                n, vq_right, bev_right, fsf_right = counts[part, h, b]
                if n:
                    span = f"{CONFIDENCE_BINS[b]:.1f}-{CONFIDENCE_BINS[b + 1]:.1f}"
                    lines.append(
                        f"| {h + 1} | {span} | {int(n)} | {vq_right / n:.1%} | "
                        f"{bev_right / n:.1%} | {fsf_right / n:.1%} |"
                    )
        tables[name] = "\n".join(lines)
    return tables


class FromTwin:
    """A forecast built from the noiseless twin of each window: ``part`` "truth" is the twin's
    future itself; "history" the ``given`` forecast made from the twin's history; "movers" /
    "rest" paste the twin's future into the ``given`` forecast in the columns that hold a
    movable class (in the twin's future or the forecast) / in all other columns. Reads the
    twin windows in the order :func:`bench_unseen.score` visits them (every other one)."""

    def __init__(self, name: str, twin: Any, given: Method, part: str) -> None:
        self.name, self.twin, self.given, self.part = name, twin, given, part
        self.index = 0

    def predict(self, batch: dict[str, Any]) -> Prediction:
        twin = self.twin[self.index]
        self.index += 2
        truth = twin["future"][None]  # (1, F, X, Y, Z)
        if self.part == "truth":
            return Prediction(labels=truth)
        if self.part == "history":
            arrays = {k: v[None] for k, v in twin.items() if isinstance(v, np.ndarray)}
            return self.given.predict(arrays)
        labels = self.given.predict(batch).labels
        movers = (np.isin(truth, MOVABLE_CLASSES) | np.isin(labels, MOVABLE_CLASSES)).any(
            -1, keepdims=True
        )
        pasted = movers if self.part == "movers" else ~movers
        return Prediction(labels=np.where(pasted, truth, labels))


def noise_budget(demo: Path, windows: Any, given: Method) -> str:
    """The table of the noiseless truth and the pastes (see the module's docstring)."""
    settings = dataset_settings(demo / "data")
    grid = settings["grid"]
    with tempfile.TemporaryDirectory() as folder:
        generate(
            folder,
            scenes=settings["train"] + settings["val"] + settings["test"],
            frames=settings["frames"],
            seed=settings["seed"],
            grid=grid,
            split_val=settings["val"],
            split_test=settings["test"],
            progress=False,
            border_noise=0.0,
            flicker=0.0,
        )
        twin = OccWindows(folder, "test", windows.history, windows.future, grid=grid)
        methods: list[Method] = [
            given,
            FromTwin("the truth without its label noise", twin, given, "truth"),
            FromTwin("the input, made from the history without noise", twin, given, "history"),
            FromTwin("the input, movers' columns from that truth", twin, given, "movers"),
            FromTwin("the input, all other columns from that truth", twin, given, "rest"),
        ]
        return markdown(score(windows, methods), horizons=(1, 4))


def per_class(
    scores: dict[str, dict[str, Any]], names: list[str], horizons: tuple[int, ...]
) -> str:
    """Per semantic class, the IoU of each of ``names`` at ``horizons`` (all voxels); classes
    absent from the truth (100 under the OccWorld protocol) are left out."""
    reports = {n: scores[n]["all"].compute().horizons for n in names}
    head = " | ".join(f"{display_name(n)}, Next-{'/'.join(map(str, horizons))}" for n in names)
    lines = [f"| class | {head} |", "|---" * (1 + len(names)) + "|"]
    for c in reports[names[0]][0].per_class:
        values = [[reports[n][h - 1].per_class[c] for h in horizons] for n in names]
        if all(v == 100.0 for row in values for v in row):
            continue
        cells = [" / ".join(f"{v or 0:.1f}" for v in row) for row in values]
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demo", type=Path, required=True, help="output folder of fsfnet demo")
    args = parser.parse_args()
    torch.set_num_threads(1)
    checkpoint = args.demo / "train" / "fusion" / "best.pt"
    model = FSFNet.load(checkpoint, "cpu")
    cfg = model.cfg
    windows = OccWindows(
        args.demo / "data", "test", cfg.data.history, cfg.data.future, grid=cfg.data.grid
    )
    reads = input_baseline(cfg.data.past_poses, cfg.fusion.bev_motion, cfg.fusion.bev_edge)
    methods: list[Method] = [
        build_method("bevflow-poses"),
        BEVFlow("bevflow-true-motion", ego_motion=True),
        build_method("bevflow-instances-poses"),
        BEVFlow("bevflow-instances-true-motion", motion="instances", ego_motion=True),
    ]
    if reads not in ("bevflow-poses", "bevflow-instances-poses"):  # the model's own input
        given = build_method(reads)
        assert isinstance(given, BEVFlow)
        true_motion = BEVFlow(f"{reads} on the true motion", given.motion, True, edge=given.edge)
        methods += [given, true_motion]
    methods += [
        build_method("vq-mamba", str(checkpoint), "cpu"),
        build_method("fsfnet", str(checkpoint), "cpu"),
        InputOracle(model),
        TokenizerCeiling(model),
    ]
    started = time.perf_counter()
    scores = score(windows, methods)
    print(f"{(len(windows) + 1) // 2} test windows of {args.demo}, FSF-Net reads {reads}\n")
    print(markdown(scores, horizons=(1, 4)))
    print("\nIoU per class (classes the test scenes hold):\n")
    print(per_class(scores, [reads, "vq-mamba", TokenizerCeiling.name], (1, 4)))
    tables = disagreements(model, windows)
    print("\nIn the columns BEV flow saw, where VQ-Mamba's label differs from the BEV input's:\n")
    print(tables["covered"])
    print("\nThe same in the band entering the grid (BEV flow's guess there: its edge):\n")
    print(tables["band"])
    print("\nUp to the truth's own noise (the test scenes generated again without it):\n")
    print(noise_budget(args.demo, windows, build_method(reads)))
    print(f"\n({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
