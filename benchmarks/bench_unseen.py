"""A trained model on driving worlds it never saw: does FSF-Net stay near its BEV-flow input?

Writes synthetic worlds with other generator settings and seeds than the demo's (denser
traffic on hillier, rougher ground; sparse traffic with little label noise; classes swapped)
and builds a street world by hand (``fsfnet.testing.street_sequences``: no generator, no
noise, other layout and speeds), evaluates the
baselines and the learned methods of a checkpoint on them and on the demo's own test scenes,
and splits each score into the band entering the grid (columns the BEV-flow warp of the
last frame did not see: it forecasts free space there, or with its edge extended the edge
columns' static voxels) and the rest. Nothing here picks a
checkpoint: the worlds are kept out of training and selection.

    python benchmarks/bench_unseen.py --demo fsfnet-demo     # after `fsfnet demo`
    python benchmarks/bench_unseen.py --demo D --ablation    # also the no-vq, free-edge fusions
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fsfnet.data.occ3d import OccWindows
from fsfnet.data.synth import generate
from fsfnet.ego_motion import window_homographies
from fsfnet.evaluate.command import checkpoint_data_config
from fsfnet.evaluate.methods import Method, Renamed, build_method, display_name
from fsfnet.metrics import OccupancyMetrics
from fsfnet.models.ego_align import align_history
from fsfnet.testing import street_sequences

# Generator settings of the unseen worlds (the demo's world is the generator's default).
WORLDS: dict[str, dict[str, Any]] = {
    "dense, hilly, rough": {"seed": 911, "density": 2.5, "hills": 1.5, "roughness": 0.3,
                            "pose_jitter_deg": 1.0},
    "sparse, clean": {"seed": 912, "density": 0.5, "border_noise": 0.05, "flicker": 0.0,
                      "holes": 0.0, "hills": 0.3},
    # the demo's world with classes swapped (road <-> sidewalk, buildings <-> vegetation): a
    # town laid out unlike any the model saw, the case where learned priors mislead
    "swapped classes": {"seed": 913, "relabel": {11: 13, 13: 11, 15: 16, 16: 15}},
}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demo", type=Path, required=True, help="output folder of fsfnet demo")
    parser.add_argument("--scenes", type=int, default=2, help="scenes per unseen world")
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument(
        "--ablation", action="store_true", help="also the demo's no-vq (and free-edge) fusions"
    )
    parser.add_argument("--out", type=Path, default=Path("runs/unseen"), help="the worlds' data")
    args = parser.parse_args()
    torch.set_num_threads(1)
    checkpoint = args.demo / "train" / "fusion" / "best.pt"
    # the paper's BEV flow, the per-object one, both on the past poses, and the per-object
    # ones with the band extended from the grid's edge (the tiny preset reads the last: on the
    # past poses where a world has them, else estimated)
    baselines = (
        "copy",
        "bevflow",
        "bevflow-instances",
        "bevflow-poses",
        "bevflow-instances-poses",
        "bevflow-instances-edge",
        "bevflow-instances-poses-edge",
    )
    methods: list[Method] = [build_method(n, None) for n in baselines]
    methods += [build_method(n, str(checkpoint), "cpu") for n in ("vq-mamba", "fsfnet")]
    for ablation in ("no-vq", "fsfnet-free-edge") if args.ablation else ():
        variant = args.demo / "train" / ablation / "fusion" / "best.pt"
        if ablation == "no-vq" or variant.is_file():  # no-vq must be there; the other may
            methods.append(Renamed(ablation, build_method("fsfnet", str(variant), "cpu")))
    grid = checkpoint_data_config(str(checkpoint))["grid"]
    splits = {"demo test scenes (seen world)": (args.demo / "data", "test")}
    for name, knobs in WORLDS.items():
        folder = args.out / name.replace(", ", "-")
        if not (folder / "gts").is_dir():
            settings = dict(knobs)
            relabel = settings.pop("relabel", None)
            generate(
                folder,
                scenes=args.scenes,
                frames=args.frames,
                seed=settings.pop("seed"),
                grid=grid,  # type: ignore[arg-type]
                split_val=args.scenes,
                **settings,
            )
            if relabel:
                swap_labels(folder, relabel)
        splits[f"unseen: {name}"] = (folder, "val")
    worlds: dict[str, Any] = {
        title: OccWindows(data, split, 4, 4, grid=grid)  # type: ignore[arg-type]
        for title, (data, split) in splits.items()
    }
    street = [s for seed in range(args.scenes) for s in street_sequences(grid, args.frames, seed)]
    worlds["unseen: a street built by hand"] = [{"history": h, "future": f} for h, f in street]
    for title, windows in worlds.items():
        started = time.perf_counter()
        # the street has no poses: its learned rows estimate the ego motion (and warn)
        posed = "rel_motion" in windows[0]
        tables = score(windows, [m for m in methods if posed or "-poses" not in m.name])
        seconds = time.perf_counter() - started
        print(f"\n{title}: {(len(windows) + 1) // 2} windows ({seconds:.0f} s)")
        print(markdown(tables))


def swap_labels(folder: Path, mapping: dict[int, int]) -> None:
    """Rewrite every ``labels.npz`` under ``folder`` with its semantics relabelled."""
    lookup = np.arange(256, dtype=np.uint8)
    for old, new in mapping.items():
        lookup[old] = new
    for path in folder.glob("gts/*/*/labels.npz"):
        with np.load(path) as npz:
            arrays = {key: npz[key] for key in npz.files}
        arrays["semantics"] = lookup[arrays["semantics"]]
        np.savez_compressed(path, **arrays)


def score(windows: Any, methods: list[Method]) -> dict[str, dict[str, OccupancyMetrics]]:
    """Per method: OccWorld-protocol metrics on all voxels, on the entering band, on the rest
    (the two parts under the occ3d protocol's mask, so empty classes are skipped)."""
    tables = {
        m.name: {
            "all": OccupancyMetrics(4),
            "band": OccupancyMetrics(4, protocol="occ3d"),
            "rest": OccupancyMetrics(4, protocol="occ3d"),
        }
        for m in methods
    }
    for index in range(0, len(windows), 2):  # every other window, as the demo scores them
        sample = windows[index]
        batch = {k: v[None] for k, v in sample.items() if isinstance(v, np.ndarray)}
        motion = None  # the band the pose-driven forecasts leave, where the window has poses
        if "rel_motion" in batch:
            past = batch["rel_motion"][:, : batch["history"].shape[1] - 1]
            motion = window_homographies(past, 4, batch["history"].shape[2:4])
        covered = align_history(batch["history"], 4, motion)[1][:, :, -1]  # (1, F, X, Y)
        band = np.broadcast_to(~covered[..., None], batch["future"].shape)
        for method in methods:
            labels = method.predict(batch).labels
            parts = tables[method.name]
            parts["all"].update(labels, batch["future"])
            parts["band"].update(labels, batch["future"], band)
            parts["rest"].update(labels, batch["future"], ~band)
    return tables


def markdown(
    tables: dict[str, dict[str, OccupancyMetrics]], horizons: tuple[int, ...] = (4,)
) -> str:
    """One row per method: every horizon on all voxels, then the band and the rest at
    ``horizons``."""
    head = "| Method | " + " | ".join(f"Next-{h} IoU / mIoU" for h in range(1, 5))
    split = [f"{part} Next-{h} IoU / mIoU" for part in ("band", "rest") for h in horizons]
    lines = [head + " | " + " | ".join(split) + " |", "|---" * (5 + len(split)) + "|"]
    for name, parts in tables.items():
        cells = [f"{h.iou:.2f} / {h.miou:.2f}" for h in parts["all"].compute().horizons]
        for part in ("band", "rest"):
            report = parts[part].compute().horizons
            cells += [f"{report[h - 1].iou:.2f} / {report[h - 1].miou:.2f}" for h in horizons]
        lines.append(f"| {display_name(name)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
