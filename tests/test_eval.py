"""Methods, runner, report and the ``fsfnet eval`` / ``fsfnet vis`` commands end to end."""

from __future__ import annotations

import csv
import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from fsfnet import bevflow
from fsfnet.cli import main
from fsfnet.data.occ3d import OccWindows
from fsfnet.errors import InputError
from fsfnet.evaluate.methods import CopyLast, Prediction, build_method
from fsfnet.evaluate.report import markdown, planning_table
from fsfnet.evaluate.runner import collate_numpy, evaluate
from fsfnet.labels import FREE
from fsfnet.metrics import OccupancyMetrics
from fsfnet.planning_metrics import (
    PlanningMetrics,
    constant_velocity,
    obstacle_map,
    obstacles_in_reference_frame,
)

GRID = (32, 32, 8)
VOXEL = 0.4


def _world(x: np.ndarray, y: np.ndarray, z: np.ndarray, t: int) -> np.ndarray:
    """Label of global points at frame t: road, a sidewalk strip, a wall, a moving car."""
    labels = np.full(x.shape, FREE, dtype=np.uint8)
    ground = z < 0.4
    labels[ground] = np.where(np.abs(y[ground]) < 3.5, 11, 13)
    wall = (y > 5.0) & (y < 6.0) & (z < 3.0) & (np.floor(x / 3) % 2 == 0)
    labels[wall] = 15
    car_x = 4.0 + 1.6 * t
    car = (np.abs(x - car_x) < 2.0) & (np.abs(y + 1.5) < 0.9) & (z >= 0.4) & (z < 1.8)
    labels[car] = 4
    return labels


def _write_dataset(root: Path, frames: int = 8, split: str = "val") -> None:
    """A tiny Occ3D-layout dataset: one scene, the ego driving forward 1 m per frame."""
    i, j, k = np.meshgrid(*[np.arange(n) for n in GRID], indexing="ij")
    ex = -GRID[0] * VOXEL / 2 + VOXEL * (i + 0.5)
    ey = -GRID[1] * VOXEL / 2 + VOXEL * (j + 0.5)
    ez = -1.0 + VOXEL * (k + 0.5) + 1.0  # z index 0 is the ground layer
    infos = []
    for t in range(frames):
        ego_x = 1.0 * t
        semantics = _world(ex + ego_x, ey, ez, t)
        camera = ex > -4.0  # the camera does not see the region behind the ego
        token = f"tok{t:02d}"
        folder = root / "gts" / "scene-0001" / token
        folder.mkdir(parents=True)
        np.savez_compressed(
            folder / "labels.npz",
            semantics=semantics,
            mask_lidar=np.ones(GRID, dtype=np.uint8),
            mask_camera=camera.astype(np.uint8),
        )
        infos.append(
            {
                "token": token,
                "ego2global_translation": [ego_x, 0.0, 0.0],
                "ego2global_rotation": [1.0, 0.0, 0.0, 0.0],
                "gt_ego_fut_trajs": np.zeros((6, 2)),
                "pose_mode": 1,
            }
        )
    with open(root / f"nuscenes_infos_{split}_temporal_v3_scene.pkl", "wb") as handle:
        pickle.dump({"infos": {"scene-0001": infos}}, handle)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("occ")
    _write_dataset(root)
    return root


class Oracle:
    """A method that knows the future: every score must be perfect."""

    name = "oracle"

    def predict(self, batch: dict) -> Prediction:
        return Prediction(labels=batch["future"].copy(), traj=batch["future_traj"].copy())


def test_copy_repeats_the_last_history_frame() -> None:
    history = np.random.default_rng(0).integers(0, 18, (2, 3, 4, 4, 2)).astype(np.uint8)
    prediction = CopyLast().predict({"history": history, "future": np.zeros((2, 5, 4, 4, 2))})
    assert prediction.labels.shape == (2, 5, 4, 4, 2)
    for f in range(5):
        np.testing.assert_array_equal(prediction.labels[:, f], history[:, -1])
    assert prediction.traj is None


def test_bevflow_method_passes_future_ego_motion(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: dict = {}

    def fake_forecast(history: np.ndarray, steps: int = 4, **kwargs: object) -> np.ndarray:
        seen.update(kwargs, steps=steps)
        return np.repeat(history[:, -1:], steps, axis=1)

    monkeypatch.setattr(bevflow, "forecast", fake_forecast, raising=False)
    rel = np.arange(2 * 6 * 16, dtype=np.float64).reshape(2, 6, 4, 4)  # H + F - 1 = 6
    batch = {
        "history": np.zeros((2, 4, 4, 4, 2), np.uint8),
        "future": np.zeros((2, 3, 4, 4, 2), np.uint8),
        "rel_motion": rel,
    }
    build_method("bevflow", ego_motion=True).predict(batch)
    assert seen["steps"] == 3 and "motion" not in seen
    np.testing.assert_array_equal(seen["ego_motion"], rel[:, 3:])  # from the last history frame
    seen.clear()
    build_method("bevflow-cv").predict(batch)
    assert seen["motion"] == "constant-velocity" and "ego_motion" not in seen
    seen.clear()
    build_method("bevflow-instances").predict(batch)
    assert seen["motion"] == "instances" and "ego_motion" not in seen


def test_learned_method_needs_a_checkpoint() -> None:
    with pytest.raises(InputError, match="checkpoint"):
        build_method("fsfnet")


@pytest.mark.parametrize("checkpoint", [None, "/nonexistent.pt"])
def test_unknown_method_lists_the_valid_names(checkpoint: str | None) -> None:
    with pytest.raises(InputError, match="unknown method 'bogus'") as info:
        build_method("bogus", checkpoint)
    message = str(info.value)
    assert "needs a checkpoint" not in message
    for valid in (
        "copy",
        "bevflow",
        "bevflow-cv",
        "bevflow-instances",
        "-edge",
        "fsfnet",
        "no-fusion",
    ):
        assert valid in message


@pytest.mark.skipif(not hasattr(bevflow, "forecast"), reason="BEV-flow engine not built yet")
def test_bevflow_runs_on_a_real_sample(dataset: Path) -> None:
    windows = OccWindows(dataset, "val", 4, 4, grid=GRID)
    batch = collate_numpy([windows[0]])
    labels = build_method("bevflow").predict(batch).labels
    assert labels.shape == batch["future"].shape and labels.dtype == np.uint8


def test_oracle_scores_perfectly_and_baseline_planner_is_scored(dataset: Path) -> None:
    windows = OccWindows(dataset, "val", 3, 2, grid=GRID)
    results = evaluate(windows, [Oracle(), CopyLast()], "occ3d", batch_size=2, progress=False)
    assert results.samples == len(windows) == 4
    oracle = results.methods["oracle"].horizons
    assert all(h.iou == pytest.approx(100.0) and h.miou == pytest.approx(100.0) for h in oracle)
    assert results.methods["copy"].horizons[0].iou < 100.0
    assert list(results.planning) == ["oracle", "constant-velocity", "constant-acceleration"]
    assert results.planning["oracle"].l2["1s"] == pytest.approx(0.0)
    # the ego drives 1 m per frame: the constant-velocity plan is exact here too
    assert results.planning["constant-velocity"].l2["1s"] == pytest.approx(0.0, abs=1e-5)
    assert results.planning["constant-acceleration"].l2["1s"] == pytest.approx(0.0, abs=1e-5)
    text = markdown(results)
    assert "Protocol: **occ3d**" in text and "| Copy-Paste | Next-2 |" in text
    assert "| Constant velocity |" in planning_table(results)


def test_runner_accepts_a_loader_and_a_limit(dataset: Path) -> None:
    from fsfnet.data.loader import collate

    windows = OccWindows(dataset, "val", 3, 2, grid=GRID)
    loader = [collate([windows[i], windows[i + 1]]) for i in (0, 2)]
    whole = evaluate(loader, [CopyLast()], progress=False)
    direct = evaluate(windows, [CopyLast()], batch_size=3, progress=False)
    assert whole.methods["copy"].horizons[1].miou == pytest.approx(
        direct.methods["copy"].horizons[1].miou
    )
    assert evaluate(loader, [CopyLast()], limit=3, progress=False).samples == 3
    with pytest.raises(InputError, match="unique"):
        evaluate(windows, [CopyLast(), CopyLast()], progress=False)


def test_eval_command_end_to_end(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval"
    argv = ["eval", "--data", str(dataset), "--split", "val", "--method", "copy"]
    argv += ["--grid", *map(str, GRID), "--out", str(out), "--vis", "1", "--batch-size", "2"]
    assert main(argv) == 0
    # an --out that cannot be a folder fails at once, not after the evaluation
    assert main([*argv[:-6], "--out", str(out / "results.json" / "x")]) == 2
    assert main([*argv[:-4], "--vis", "-1"]) == 2
    document = json.loads((out / "results.json").read_text())
    assert document["protocol"] == "occworld"
    assert (document["history"], document["future"]) == (4, 4)
    assert document["source"] == {
        "data": str(dataset),
        "split": "val",
        "info_file": str(OccWindows(dataset, "val", grid=GRID).info_file),
        "checkpoint": None,
    }
    # the same numbers from the metrics module run independently
    windows = OccWindows(dataset, "val", 4, 4, grid=GRID)
    metrics = OccupancyMetrics(horizons=4)
    planning = PlanningMetrics(steps=4)
    for i in range(len(windows)):
        batch = collate_numpy([windows[i]])
        metrics.update(np.repeat(batch["history"][:, -1:], 4, axis=1), batch["future"])
        planning.update(
            constant_velocity(batch["history_traj"], 4),
            batch["future_traj"],
            obstacles_in_reference_frame(obstacle_map(batch["future"]), batch["ego_poses"]),
        )
    expected = metrics.compute()
    assert document["samples"] == len(windows) == 1
    for got, want in zip(document["methods"]["copy"], expected.horizons, strict=True):
        assert got["iou"] == pytest.approx(want.iou)
        assert got["miou"] == pytest.approx(want.miou)
        assert got["bev_miou"] == pytest.approx(want.bev_miou)
        assert got["per_class"]["car"] == pytest.approx(want.per_class["car"])
    plan = planning.compute().to_dict()
    for key in ("l2", "l2_at", "collision", "collision_at"):
        assert document["planning"]["constant-velocity"][key] == pytest.approx(plan[key])
    with (out / "results.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    miou_row = next(r for r in rows if r["metric"] == "miou" and r["horizon"] == "1")
    assert float(miou_row["value"]) == pytest.approx(expected.horizons[0].miou)
    assert all((r["protocol"], r["history"], r["future"]) == ("occworld", "4", "4") for r in rows)
    assert {r["kind"] for r in rows} == {"occupancy", "planning"}
    assert len(list(out.glob("scene-*_t*_bev.png"))) == 1
    assert next(out.glob("scene-*_t*_3d.png")).stat().st_size > 10_000


def test_vis_command_writes_pictures(dataset: Path, tmp_path: Path) -> None:
    argv = ["vis", "--data", str(dataset), "--method", "copy", "--history", "3", "--future", "2"]
    argv += ["--grid", *map(str, GRID), "--out", str(tmp_path), "--n", "2", "--voxels", "0"]
    assert main(argv) == 0
    names = ["scene-0001_t000_bev.png", "scene-0001_t001_bev.png"]
    assert sorted(p.name for p in tmp_path.glob("*.png")) == names
    # a later window adds its picture beside the others instead of overwriting the first
    assert main([*argv[:-4], "--n", "1", "--start", "2", "--voxels", "0"]) == 0
    assert sorted(p.name for p in tmp_path.glob("*.png")) == [*names, "scene-0001_t002_bev.png"]


def test_synth_then_eval_end_to_end(tmp_path: Path) -> None:
    """``fsfnet synth`` + ``fsfnet eval --protocol occ3d`` agree with the metrics module."""
    data, out = tmp_path / "synth", tmp_path / "eval"
    grid = ["64", "64", "16"]
    synth = ["synth", "--out", str(data), "--scenes", "2", "--frames", "9", "--seed", "3"]
    assert main([*synth, "--grid", *grid]) == 0
    argv = ["eval", "--data", str(data), "--method", "copy,bevflow", "--protocol", "occ3d"]
    assert main([*argv, "--grid", *grid, "--out", str(out)]) == 0
    document = json.loads((out / "results.json").read_text())
    windows = OccWindows(data, "val", 4, 4, grid=(64, 64, 16))
    assert document["protocol"] == "occ3d" and document["samples"] == len(windows) == 2
    expected = {
        name: OccupancyMetrics(horizons=4, protocol="occ3d") for name in ("copy", "bevflow")
    }
    for i in range(len(windows)):
        sample = windows[i]
        copy = np.repeat(sample["history"][None, -1:], 4, axis=1)
        flow = bevflow.forecast(sample["history"], steps=4)[None]
        for name, labels in (("copy", copy), ("bevflow", flow)):
            expected[name].update(labels, sample["future"][None], sample["mask_camera"][None])
    for name, metrics in expected.items():
        for got, want in zip(document["methods"][name], metrics.compute().horizons, strict=True):
            assert got["iou"] == pytest.approx(want.iou)
            assert got["miou"] == pytest.approx(want.miou)
            assert got["bev_iou"] == pytest.approx(want.bev_iou)
            for cls, value in want.per_class.items():
                assert got["per_class"][cls] == (None if value is None else pytest.approx(value))


def test_agent_boxes_count_as_obstacles() -> None:
    """A batch's optional ``future_boxes`` join the occupancy obstacles of the collision test."""
    frames = np.full((1, 2, 64, 64, 4), FREE, dtype=np.uint8)  # nothing occupied
    boxes = np.full((1, 2, 1, 5), np.nan)
    boxes[0, 1, 0] = (4.5, 0.0, 0.0, 4.0, 1.8)  # a car 4.5 m ahead at the second step
    batch = {
        "history": frames,
        "future": frames,
        "mask_camera": np.ones(frames.shape, dtype=bool),
        "history_traj": np.array([[[-2.0, 0.0], [0.0, 0.0]]], dtype=np.float32),
        "future_traj": np.zeros((1, 2, 2), dtype=np.float32),  # the ground truth waits
        "future_boxes": boxes,
    }
    results = evaluate([batch], [CopyLast()], progress=False)
    # constant velocity drives 2 m per frame into the car; the ground truth does not
    assert results.planning["constant-velocity"].collision_at == pytest.approx(
        {"0.5s": 0.0, "1s": 100.0, "avg": 100.0}
    )
    del batch["future_boxes"]
    assert evaluate([batch], [CopyLast()], progress=False).planning[
        "constant-velocity"
    ].collision_at["1s"] == pytest.approx(0.0)


def test_data_sizes_default_to_the_checkpoints(dataset: Path, tmp_path: Path) -> None:
    import argparse

    import torch

    from fsfnet.errors import CheckpointError
    from fsfnet.evaluate.command import add_arguments, open_data

    checkpoint = tmp_path / "model.pt"
    config = {"data": {"history": 3, "future": 2, "grid": list(GRID)}}
    layout = {"format": "fsfnet-checkpoint", "version": 1, "stage": "", "step": 0, "epoch": 0}
    torch.save({**layout, "config": config, "model": {}}, checkpoint)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    base = ["--data", str(dataset), "--checkpoint", str(checkpoint)]
    windows = open_data(parser.parse_args(base))
    assert (windows.history, windows.future, windows.grid) == (3, 2, GRID)
    windows = open_data(parser.parse_args([*base, "--future", "1"]))
    assert (windows.history, windows.future) == (3, 1)
    # no checkpoint: the paper's 4 + 4 on a 200 x 200 x 16 grid (this dataset's files differ)
    windows = open_data(parser.parse_args(["--data", str(dataset)]))
    assert (windows.history, windows.future, windows.grid) == (4, 4, (200, 200, 16))
    torch.save({"model": {}}, checkpoint)
    with pytest.raises(CheckpointError, match=r"model\.pt"):
        open_data(parser.parse_args(base))
    bad = {"data": {"history": 1, "future": 2, "grid": list(GRID)}}
    torch.save({**layout, "config": bad, "model": {}}, checkpoint)
    with pytest.raises(CheckpointError, match=r"invalid config: data\.history must be >= 2"):
        open_data(parser.parse_args(base))
    whole = checkpoint.read_bytes()
    for damaged in (b"not a checkpoint at all", whole[: len(whole) // 2]):
        checkpoint.write_bytes(damaged)
        with pytest.raises(CheckpointError, match=r"model\.pt: not a torch checkpoint"):
            open_data(parser.parse_args(base))


def test_the_pictures_compare_fsfnet_with_the_bev_flow_its_checkpoint_reads(
    tmp_path: Path,
) -> None:
    import argparse

    import torch

    from fsfnet.evaluate.command import sources_row

    layout = {"format": "fsfnet-checkpoint", "version": 1, "stage": "", "step": 0, "epoch": 0}
    checkpoint = tmp_path / "model.pt"
    for past_poses, motion, edge, row in (
        (True, "instances", "extend", "bevflow-instances-poses-edge"),
        (True, "instances", "free", "bevflow-instances-poses"),
        (True, "last-pair", "free", "bevflow-poses"),
        (False, "last-pair", "free", "bevflow"),
    ):
        fusion = {"bev_motion": motion, "bev_edge": edge}
        config = {"data": {"past_poses": past_poses}, "fusion": fusion}
        torch.save({**layout, "config": config, "model": {}}, checkpoint)
        assert sources_row(argparse.Namespace(checkpoint=str(checkpoint))) == row
    assert sources_row(argparse.Namespace(checkpoint=None)) is None
