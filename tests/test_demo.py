"""``fsfnet demo`` end to end with a tiny budget and grid."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from fsfnet.cli import build_parser, main
from fsfnet.demo import _ensure_data, dataset_settings

GRID = (32, 32, 16)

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


def test_demo_writes_table_results_and_pictures(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--minutes", "0.15", "--grid", "32", "32", "16"]
    args += ["--train-scenes", "1", "--val-scenes", "1", "--test-scenes", "1", "--frames", "9"]
    args += ["--pictures", "1"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    for name in ("Copy-Paste", "BEV-Flow", "VQ-Mamba", "FSF-Net", "Next-4 mIoU"):
        assert name in printed
    assert str(out) in printed  # says where everything is
    assert "predictor (validation): code accuracy" in printed  # beside repeating the codes

    results = json.loads((out / "results.json").read_text())
    assert (results["history"], results["future"], results["samples"]) == (4, 4, 1)
    assert set(results["methods"]) == set(METHODS)
    for rows in results["methods"].values():
        assert [r["horizon"] for r in rows] == [1, 2, 3, 4]
        assert all(0 <= r["iou"] <= 100 and 0 <= r["miou"] <= 100 for r in rows)
    # the printed table holds the numbers of results.json
    fsfnet_row = next(line for line in printed.splitlines() if line.startswith("| FSF-Net"))
    cells = [float(c) for c in fsfnet_row.strip("|").split("|")[1:]]
    expected = [r["iou"] for r in results["methods"]["fsfnet"]]
    expected += [r["miou"] for r in results["methods"]["fsfnet"]]
    assert cells == pytest.approx(expected, abs=0.006)
    assert "fsfnet" in results["planning"]

    assert (out / "results.csv").stat().st_size > 0
    assert list((out / "pictures").glob("*_bev.png"))
    assert list((out / "pictures").glob("*_sources.png"))  # where each source was used
    for stage in ("tokenizer", "predictor", "fusion"):
        assert (out / "train" / stage / "best.pt").is_file()
    assert (out / "train" / "metrics.jsonl").is_file()
    # the tiny preset's config but the grid: its model reads the past ego poses
    config = json.loads((out / "train" / "config.json").read_text())
    assert config["data"] == {"history": 4, "future": 4, "grid": list(GRID), "past_poses": True}

    # a second run reuses the dataset instead of writing it again
    stamp = (out / "data" / "demo-dataset.txt").stat().st_mtime_ns
    parsed = build_parser().parse_args(args)
    assert _ensure_data(out / "data", GRID, parsed) == out / "data"
    assert (out / "data" / "demo-dataset.txt").stat().st_mtime_ns == stamp
    assert dataset_settings(out / "data") == {
        "grid": GRID,
        **{k: getattr(parsed, f"{k}_scenes") for k in ("train", "val", "test")},
        "frames": parsed.frames,
        "seed": parsed.seed,
    }
    assert "generating" not in capsys.readouterr().out


def test_demo_ablation_reports_the_no_vq_single_homography_and_free_edge_fusions(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--minutes", "0.1", "--grid", "32", "32", "16"]
    args += ["--train-scenes", "1", "--val-scenes", "1", "--test-scenes", "1", "--frames", "9"]
    args += ["--pictures", "0", "--ablation"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "FSF-Net w/o VQ-Mamba" in printed and "FSF-Net, single-homography" in printed
    assert "FSF-Net, band left free" in printed
    reads = "BEV-Flow (per object, past poses, edge extended)"
    assert f"the better of its inputs {reads} and VQ-Mamba" in printed
    results = json.loads((out / "results.json").read_text())
    assert set(results["methods"]) == {*METHODS, "no-vq", "fsfnet-last-pair", "fsfnet-free-edge"}
    free = torch.load(
        out / "train" / "fsfnet-free-edge" / "fusion" / "best.pt",
        map_location="cpu",
        weights_only=True,
    )
    assert free["config"]["fusion"]["bev_edge"] == "free"
    single = torch.load(
        out / "train" / "fsfnet-last-pair" / "fusion" / "best.pt",
        map_location="cpu",
        weights_only=True,
    )
    assert single["config"]["fusion"]["bev_motion"] == "last-pair"
    checkpoint = torch.load(
        out / "train" / "no-vq" / "fusion" / "best.pt", map_location="cpu", weights_only=True
    )
    assert checkpoint["config"]["fusion"]["vq_input"] is False
    main_run = torch.load(
        out / "train" / "fusion" / "best.pt", map_location="cpu", weights_only=True
    )
    assert main_run["config"]["fusion"]["vq_input"] is True
    assert main_run["config"]["fusion"]["bev_motion"] == "instances"  # the tiny preset's
    assert main_run["config"]["fusion"]["bev_edge"] == "extend"
    # both fusions start from the same predictor
    predictor = [k for k in main_run["model"] if k.startswith("vq.predictor.")]
    assert all(torch.equal(main_run["model"][k], checkpoint["model"][k]) for k in predictor)


def test_the_verdict_weighs_fsfnet_against_the_bev_flow_it_reads() -> None:
    from types import SimpleNamespace

    from fsfnet.demo import ordering_verdict

    def rows(*mious: float) -> SimpleNamespace:
        return SimpleNamespace(horizons=[SimpleNamespace(miou=m) for m in mious])

    results = SimpleNamespace(
        methods={
            "fsfnet": rows(60.0, 50.0),
            "bevflow": rows(50.0, 40.0),
            "bevflow-poses": rows(59.0, 51.0),
            "vq-mamba": rows(55.0, 45.0),
        }
    )
    paper = ordering_verdict(results)  # type: ignore[arg-type]
    assert "+5.00, +5.00" in paper and "above both at every horizon" in paper
    own = ordering_verdict(results, "bevflow-poses")  # type: ignore[arg-type]
    assert "BEV-Flow (past poses)" in own and "+1.00, -1.00" in own and "NOT above" in own
