"""Three-stage training through the CLI on a tiny synthetic dataset (32 x 32 x 16 grid)."""

from __future__ import annotations

import functools
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from fsfnet.cli import main
from fsfnet.config import FSFNetConfig
from fsfnet.data.occ3d import OccWindows
from fsfnet.data.synth import generate
from fsfnet.models.fsfnet import FSFNet
from fsfnet.models.mamba import Mamba
from fsfnet.train.checkpoint import load_checkpoint, load_weights, save_checkpoint
from fsfnet.train.trainer import _Plan, adamw, decay_groups

GRID = (32, 32, 16)
SMALL = [
    "--preset",
    "tiny",
    "--set",
    f"data.grid={list(GRID)}",
    "--set",
    "train.val_batches=1",
    "--set",
    "train.log_every=1",
    "--set",
    "data.past_poses=false",
    "--set",
    "train.planning_keep_best=false",  # so that two steps always change the head (tested apart)
    "--device",
    "cpu",
]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # one training scene of 9 frames (2 windows: 1 step per epoch at batch 2), one val scene
    root = tmp_path_factory.mktemp("synth")
    return generate(root, scenes=2, frames=9, seed=3, grid=GRID, split_val=1, progress=False)


@pytest.fixture(scope="module")
def trained(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run")
    steps = [f"train.{s}.steps=2" for s in ("tokenizer", "predictor", "fusion")]
    args = ["train", "--data", str(dataset), "--stage", "all", "--out", str(out), *SMALL]
    for item in steps:
        args += ["--set", item]
    assert main(args) == 0
    return out


def _config() -> FSFNetConfig:
    # the past-pose ego motion has tests of its own (test_ego_motion.py)
    return FSFNetConfig.preset("tiny").override(
        [f"data.grid={list(GRID)}", "data.past_poses=false"]
    )


def _log(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def _part(state: dict[str, torch.Tensor], part: str) -> dict[str, torch.Tensor]:
    """The entries of one part (``tokenizer``, ``predictor``, ``fusion``, ``planning``)."""
    prefix = _prefixes()[part]
    return {k: v for k, v in state.items() if k.startswith(prefix + ".")}


@functools.cache
def _prefixes() -> dict[str, str]:
    model = FSFNet(_config())
    names = {id(module): name for name, module in model.named_modules()}
    return {
        part: names[id(getattr(model, part))]
        for part in ("tokenizer", "predictor", "fusion", "planning")
    }


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_all_stages_train_log_and_checkpoint(trained: Path) -> None:
    log = _log(trained)
    for stage in ("tokenizer", "predictor", "fusion"):
        train = [r for r in log if r["stage"] == stage and r.get("split") == "train"]
        val = [r for r in log if r["stage"] == stage and r.get("split") == "val"]
        assert [r["step"] for r in train] == [1, 2]
        assert all(math.isfinite(r["loss"]) and r["samples_per_s"] > 0 for r in train)
        # every epoch; the predictor and the fusion also score their starting point (copying
        # the last codes, the BEV-flow forecast)
        assert [r["step"] for r in val] == ([1, 2] if stage == "tokenizer" else [0, 1, 2])
        assert all(0 <= r["miou"] <= 100 and 0 <= r["iou"] <= 100 for r in val)
        payload = load_checkpoint(trained / stage / "last.pt")
        assert (payload["stage"], payload["step"], payload["epoch"]) == (stage, 2, 2)
        assert payload["optimizer"] is not None and payload["scheduler"] is not None
        config = FSFNetConfig.from_dict(payload["config"])
        assert config.data == _config().data and config.tokenizer == _config().tokenizer
        assert config.train.fusion.steps == 2
    fusion_val = next(r for r in log if r["stage"] == "fusion" and r.get("split") == "val")
    assert {"bevflow_miou", "vq_miou", "planning_l2"} <= fusion_val.keys()


def test_each_stage_starts_from_the_previous_one(trained: Path) -> None:
    tokenizer = load_checkpoint(trained / "tokenizer" / "best.pt")["model"]
    predictor = load_checkpoint(trained / "predictor" / "best.pt")["model"]
    fusion = load_checkpoint(trained / "fusion" / "last.pt")["model"]  # best may be step 0
    torch.manual_seed(_config().train.seed)  # the initialisation run_stages starts from
    fresh = FSFNet(_config()).state_dict()
    assert not _same(_part(tokenizer, "tokenizer"), _part(fresh, "tokenizer"))  # trained
    assert _same(_part(predictor, "tokenizer"), _part(tokenizer, "tokenizer"))  # frozen
    assert not _same(_part(predictor, "predictor"), _part(tokenizer, "predictor"))
    assert _same(_part(fusion, "tokenizer"), _part(tokenizer, "tokenizer"))
    assert _same(_part(fusion, "predictor"), _part(predictor, "predictor"))
    assert not _same(_part(fusion, "fusion"), _part(predictor, "fusion"))
    assert not _same(_part(fusion, "planning"), _part(predictor, "planning"))


def test_fusion_starts_at_the_bev_flow_and_keeps_the_best(trained: Path) -> None:
    # The untrained fusion is validated first: it scores what BEV flow scores, and best.pt
    # is the first checkpoint, among it and the trained ones, whose validation mIoU no later
    # one beats by more than the stage's keep_margin.
    stage = trained / "fusion"
    start = load_checkpoint(stage / "epoch-000.pt")
    assert start["step"] == 0
    assert start["metrics"]["miou"] == pytest.approx(start["metrics"]["bevflow_miou"])
    scores = [load_checkpoint(path)["metrics"]["miou"] for path in sorted(stage.glob("epoch-*"))]
    assert len(scores) >= 2
    margin = FSFNetConfig.from_dict(start["config"]).train.fusion.keep_margin
    assert margin == 0.1  # the tiny preset's
    kept = scores[0]
    for score in scores[1:]:
        kept = score if score > kept + margin else kept
    assert load_checkpoint(stage / "best.pt")["metrics"]["miou"] == kept


def test_predictor_keeps_its_best_code_accuracy(trained: Path) -> None:
    # The predictor is kept by its own objective: best.pt holds the highest validation code
    # accuracy among the copy it starts as and the trained checkpoints (the first one wins a
    # tie), whatever the mIoU of the decoded codes says.
    stage = trained / "predictor"
    metrics = [load_checkpoint(path)["metrics"] for path in sorted(stage.glob("epoch-*"))]
    assert len(metrics) >= 2 and metrics[0]["code_accuracy"] == metrics[0]["repeat_code_accuracy"]
    accuracies = [m["code_accuracy"] for m in metrics]
    best = load_checkpoint(stage / "best.pt")
    assert best["metrics"]["code_accuracy"] == max(accuracies)
    assert best["epoch"] == accuracies.index(max(accuracies))


def test_a_resumed_run_does_not_compare_scores_of_another_rule(
    trained: Path, dataset: Path, tmp_path: Path
) -> None:
    # A predictor run begun by a release that kept its best mIoU (tens of points) must not
    # keep that number as the bar for code accuracies (below 1): the next validation wins.
    out = tmp_path / "run"
    shutil.copytree(trained / "tokenizer", out / "tokenizer")
    args = ["train", "--data", str(dataset), "--stage", "predictor", "--out", str(out), *SMALL]
    assert main([*args, "--set", "train.predictor.epochs=1"]) == 0
    last = out / "predictor" / "last.pt"
    payload = torch.load(last, map_location="cpu", weights_only=False)
    assert payload["extra"]["score_name"] == "code_accuracy"
    del payload["extra"]["score_name"]  # as an older release wrote it, with its mIoU
    payload["extra"]["best_score"] = 50.0
    torch.save(payload, last)
    assert main([*args, "--resume", "--set", "train.predictor.epochs=2"]) == 0
    best = load_checkpoint(out / "predictor" / "best.pt")
    assert best["step"] == load_checkpoint(last)["step"] == 2
    assert best["extra"]["best_score"] == best["metrics"]["code_accuracy"]


def test_fusion_tables_learn_at_their_own_rate() -> None:
    from fsfnet.train.stages import FusionStage

    model = FSFNet(_config())
    stage = FusionStage(model, torch.device("cpu"))
    tables, rest = stage.param_groups(1e-3)
    scale = _config().train.fusion.fast_lr_scale
    assert scale > 1 and tables["lr"] == pytest.approx(1e-3 * scale) and rest["lr"] == 1e-3
    assert any(p is model.fusion.gate_pair for p in tables["params"])
    grouped = [id(p) for p in tables["params"] + rest["params"]]
    trained = [id(p) for p in stage.module.parameters() if p.requires_grad]
    assert sorted(grouped) == sorted(trained)  # every trained parameter, once


def test_predictor_copy_bonus_learns_at_its_own_rate() -> None:
    from fsfnet.train.stages import PredictorStage

    model = FSFNet(_config())
    stage = PredictorStage(model, torch.device("cpu"))
    copy, rest = stage.param_groups(1e-3)
    scale = _config().train.predictor.fast_lr_scale
    assert scale > 1 and copy["lr"] == pytest.approx(1e-3 * scale) and rest["lr"] == 1e-3
    assert copy["params"] == [model.predictor.copy_logit]
    grouped = [id(p) for p in copy["params"] + rest["params"]]
    trained = [id(p) for p in stage.module.parameters() if p.requires_grad]
    assert sorted(grouped) == sorted(trained)  # every trained parameter, once
    assert stage.validate_at_start  # the copying start is a candidate for best.pt


def test_fusion_and_planning_clip_their_gradients_apart(tmp_path: Path) -> None:
    from fsfnet.train.distributed import init_distributed
    from fsfnet.train.stages import FusionStage
    from fsfnet.train.trainer import MetricsLog, Trainer

    model = FSFNet(_config())
    stage = FusionStage(model, torch.device("cpu"))
    fusion, planning = stage.clip_sets()
    assert {id(p) for p in fusion} == {id(p) for p in model.fusion.parameters()}
    assert {id(p) for p in planning} == {id(p) for p in model.planning.parameters()}
    # a planning gradient 100x the fusion's leaves the fusion's gradient as it was
    for p in fusion:
        p.grad = torch.full_like(p, 1e-4)
    for p in planning:
        p.grad = torch.full_like(p, 1.0)
    before = [p.grad.clone() for p in fusion]
    cfg = _config()
    trainer = Trainer(
        stage, model, cfg.to_dict(), cfg.train, init_distributed("cpu"), tmp_path, MetricsLog(None)
    )
    trainer._clip_gradients()
    assert all(torch.equal(p.grad, b) for p, b in zip(fusion, before, strict=True))
    norm = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in planning]))
    assert float(norm) == pytest.approx(cfg.train.grad_clip, rel=1e-4)


def test_checkpoint_round_trip_gives_identical_outputs(
    trained: Path, dataset: Path, tmp_path: Path
) -> None:
    sample = OccWindows(dataset, "val", grid=GRID)[0]
    path = trained / "fusion" / "best.pt"
    model = FSFNet.load(path, "cpu")
    labels, traj = model.forecast(
        sample["history"], return_traj=True, history_traj=sample["history_traj"]
    )
    payload = load_checkpoint(path)
    copy = tmp_path / "copy.pt"
    save_checkpoint(copy, model=model, config=payload["config"], stage="fusion", step=2, epoch=1)
    again = FSFNet(_config())
    load_weights(again, load_checkpoint(copy), copy)
    labels2, traj2 = again.forecast(
        sample["history"], return_traj=True, history_traj=sample["history_traj"]
    )
    np.testing.assert_array_equal(labels, labels2)
    np.testing.assert_array_equal(traj, traj2)
    history = torch.from_numpy(sample["history"][None]).long()
    with torch.no_grad():
        trained_probs = again.vq_forecast(history)
        torch.manual_seed(0)
        fresh_probs = FSFNet(_config()).vq_forecast(history)
    assert torch.equal(trained_probs, model.vq_forecast(history))
    assert not torch.allclose(trained_probs, fresh_probs)  # the weights matter


def test_resume_continues_the_step_count_exactly(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    args = ["train", "--data", str(dataset), "--stage", "tokenizer", "--out", str(out), *SMALL]
    args += ["--set", "train.tokenizer.epochs=2", "--set", "train.warmup_steps=0"]
    assert main(args) == 0
    stage = out / "tokenizer"
    uninterrupted = load_checkpoint(stage / "last.pt")
    assert uninterrupted["step"] == 2
    # as if the run had died during epoch 2: its last checkpoint is the one of epoch 1
    shutil.copy(stage / "epoch-001.pt", stage / "last.pt")
    (stage / "epoch-002.pt").unlink()
    halfway = load_checkpoint(stage / "epoch-001.pt")["model"]
    assert main([*args, "--resume"]) == 0
    resumed = load_checkpoint(stage / "last.pt")
    assert (resumed["step"], resumed["epoch"]) == (2, 2)
    log = _log(out)
    events = [r for r in log if "event" in r]
    assert events == [{**events[0], "event": "resume", "stage": "tokenizer", "step": 1}]
    # the log says each step once: the lines of the steps trained again were replaced
    steps = [(r["split"], r["step"]) for r in log if "split" in r]
    assert sorted(steps) == sorted(set(steps)) and ("train", 2) in steps
    # CPU kernels are not bit-reproducible (threaded reductions: two fresh runs differ by
    # ~1e-5), so "the same run" means far closer than the last epoch's own change
    final = uninterrupted["model"]
    floats = [k for k, v in final.items() if v.is_floating_point()]
    gap = max(float((resumed["model"][k] - final[k]).abs().max()) for k in floats)
    moved = max(float((halfway[k] - final[k]).abs().max()) for k in floats)
    assert gap < 1e-3 and gap < moved / 10, (gap, moved)
    exact = [k for k, v in final.items() if not v.is_floating_point()]
    assert all(torch.equal(resumed["model"][k], final[k]) for k in exact)


def test_resume_keeps_the_runs_config_and_a_failed_start_writes_none(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    base = ["train", "--data", str(dataset), "--stage", "tokenizer", "--device", "cpu"]
    args = [*base, "--out", str(out), *SMALL, "--set", "train.tokenizer.epochs=1"]
    assert main(args) == 0
    saved = (out / "config.json").read_text()
    # no --set this time: the run's grid and epoch count, not the preset's 200 x 200 and 8
    assert main([*base, "--out", str(out), "--resume"]) == 0
    assert "resuming with the run's config" in capsys.readouterr().out
    assert (out / "config.json").read_text() == saved
    assert load_checkpoint(out / "tokenizer" / "last.pt")["epoch"] == 1
    # the newest keep_epochs epoch checkpoints stay, best.pt and last.pt with them
    longer = [*args[:-1], "train.tokenizer.epochs=4", "--set", "train.keep_epochs=2"]
    assert main([*longer, "--out", str(tmp_path / "keep")]) == 0
    kept = sorted(p.name for p in (tmp_path / "keep" / "tokenizer").glob("*.pt"))
    assert kept == ["best.pt", "epoch-003.pt", "epoch-004.pt", "last.pt"]
    # training again over a finished run needs to say whether to continue or replace it
    stamp = (out / "tokenizer" / "last.pt").stat().st_mtime_ns
    assert main(args) == 2
    assert "--resume continues it" in capsys.readouterr().err
    assert (out / "tokenizer" / "last.pt").stat().st_mtime_ns == stamp
    # a grid the dataset does not have fails before anything is written
    bad = tmp_path / "bad"
    assert main([*base, "--out", str(bad), "--set", "data.grid=[16,16,16]"]) == 2
    assert "--set data.grid=" in capsys.readouterr().err
    assert not bad.exists()


def test_fusion_without_earlier_stages_is_a_clear_error(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["train", "--data", str(dataset), "--stage", "fusion", "--out", str(tmp_path), *SMALL]
    assert main(args) == 2
    assert "train the 'predictor' stage first" in capsys.readouterr().err


def test_bad_training_settings_are_input_errors(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["train", "--data", str(dataset), "--out", str(tmp_path), *SMALL]
    assert main([*args, "--set", "train.schedule=linear"]) == 2
    assert "train.schedule" in capsys.readouterr().err
    assert main([*args, "--set", "train.nonsense=1"]) == 2
    for field in ("train.seed=100000000000000000000000", "train.tokenizer.steps=10000000000"):
        assert main([*args, "--set", field]) == 2
        assert field.split("=")[0] in capsys.readouterr().err
    config = tmp_path / "latin1.json"
    config.write_bytes(b"\xff\xfe{}")
    assert main([*args, "--config", str(config)]) == 2
    assert "cannot read config file" in capsys.readouterr().err


def test_a_stage_s_setup_counts_against_its_time_limit(
    dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import time

    from fsfnet.train.distributed import init_distributed
    from fsfnet.train.runner import StageRun, run_stages
    from fsfnet.train.trainer import FitResult, Trainer

    limits: list[float | None] = []

    def fit(self: Trainer, *_: object, time_limit_s: float | None = None) -> FitResult:
        limits.append(time_limit_s)
        return FitResult(best=None, last=None, step=0, epoch=0, metrics={}, model=self.model)

    monkeypatch.setattr(Trainer, "prepare", lambda self, windows: time.sleep(0.5))
    monkeypatch.setattr(Trainer, "fit", fit)
    run = StageRun(dataset, tmp_path, stages=("tokenizer",), time_limits={"tokenizer": 30.0})
    run_stages(_config(), run, init_distributed("cpu"))
    (limit,) = limits
    assert limit is not None and 25.0 < limit <= 29.5


def test_time_kept_for_the_last_validation_by_hand() -> None:
    from fsfnet.train.trainer import CLOSING_MARGIN, VALIDATION_SHARE, closing_reserve

    assert (CLOSING_MARGIN, VALIDATION_SHARE) == (1.5, 0.15)
    assert closing_reserve(200.0, 0.0) == 30.0  # nothing measured yet: the share
    assert closing_reserve(200.0, 4.0) == 6.0  # 1.5 x the longest validation measured
    assert closing_reserve(200.0, 25.0) == 30.0  # never more than the share


def test_only_weight_matrices_decay() -> None:
    block = Mamba(8, d_state=4)
    groups = decay_groups([{"params": list(block.parameters()), "lr": 0.5}], 0.01)
    names = {id(p): n for n, p in block.named_parameters()}
    by_rate = {g["weight_decay"]: sorted(names[id(p)] for p in g["params"]) for g in groups}
    assert by_rate == {
        0.01: ["conv1d.weight", "dt_proj.weight", "in_proj.weight", "out_proj.weight",
               "x_proj.weight"],
        0.0: ["A_log", "D", "conv1d.bias", "dt_proj.bias"],
    }  # fmt: skip
    assert all(g["lr"] == 0.5 for g in groups)


def test_adamw_takes_the_fused_kernel_and_the_default_update() -> None:
    torch.manual_seed(0)
    models = [Mamba(8, d_state=4) for _ in range(2)]
    models[1].load_state_dict(models[0].state_dict())
    groups = [decay_groups([{"params": list(m.parameters()), "lr": 0.01}], 0.01) for m in models]
    fused, plain = adamw(groups[0], 0.01), torch.optim.AdamW(groups[1], lr=0.01)
    version = tuple(int(v) for v in torch.__version__.split(".")[:2])
    assert fused.defaults["fused"] is (version >= (2, 4))  # CPU support came with 2.4
    start = models[0].in_proj.weight.detach().clone()
    x = torch.randn(2, 5, 8)
    for _ in range(3):
        for model, optimizer in zip(models, (fused, plain), strict=True):
            optimizer.zero_grad()
            model(x).square().mean().backward()
            optimizer.step()
    for a, b in zip(models[0].parameters(), models[1].parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert not torch.equal(models[0].in_proj.weight, start)


def test_warmup_cosine_schedule_by_hand() -> None:
    plan = _Plan(total=20, warmup=2, schedule="cosine", min_ratio=0.0)
    assert [plan.factor(s) for s in (0, 1)] == [0.5, 1.0]
    assert plan.factor(2) == pytest.approx(1.0)
    assert plan.factor(11) == pytest.approx(0.5)  # half way through the decay: cos(pi/2)
    assert plan.factor(20) == pytest.approx(0.0)
    short = _Plan(total=10, warmup=100, schedule="cosine", min_ratio=0.1)
    assert short.factor(0) == 1.0  # warm-up capped at a tenth of the steps (here: 1)
    assert short.factor(10) == pytest.approx(0.1)
    constant = _Plan(total=10, warmup=0, schedule="constant", min_ratio=0.0)
    assert constant.factor(7) == 1.0


def test_fusion_stage_inputs_are_the_two_coarse_forecasts(trained: Path, dataset: Path) -> None:
    from fsfnet import bevflow
    from fsfnet.data.loader import collate
    from fsfnet.train.stages import FusionStage

    model = FSFNet.load(trained / "predictor" / "best.pt", "cpu")
    windows = OccWindows(dataset, "train", grid=GRID)
    batch = collate([windows[0], windows[1]])
    stage = FusionStage(model, torch.device("cpu"))
    for _ in range(2):  # computed, then from the per-window caches
        inputs = stage.inputs(batch)
        with torch.no_grad():
            expected = model.vq_forecast(batch["history"].long())
        assert torch.equal(inputs["vq_probs"], expected)  # the model's own decoding
        motion, edge = model.cfg.fusion.bev_motion, model.cfg.fusion.bev_edge  # the preset's
        bev = bevflow.forecast(batch["history"].numpy(), 4, motion, edge=edge)  # type: ignore[arg-type]
        np.testing.assert_array_equal(inputs["bev_labels"].numpy(), bev)
        assert torch.equal(inputs["target"], batch["future"].long())
    assert not any(p.requires_grad for p in model.tokenizer.parameters())
    assert all(p.requires_grad for p in stage.module.parameters())


def test_low_trust_worlds_relabel_and_move_by_hand() -> None:
    from fsfnet.labels import FREE
    from fsfnet.train.low_trust import LowTrustWorld, low_trust_world

    world = low_trust_world(("scene-0001", 3))
    assert torch.equal(world.relabel, low_trust_world(("scene-0001", 3)).relabel)  # fixed
    assert world.shift == low_trust_world(("scene-0001", 3)).shift
    assert sorted(world.relabel.tolist()) == list(range(18)) and int(world.relabel[FREE]) == FREE
    worlds = [low_trust_world(("scene-0001", t)) for t in range(40)]
    assert all(int((w.relabel != torch.arange(18)).sum()) in (0, 2, 4, 6) for w in worlds)
    assert {w.shift for w in worlds} == {-2, -1, 0, 1, 2}
    assert all(w.shift or bool((w.relabel != torch.arange(18)).any()) for w in worlds)
    column = torch.tensor([11, 11, 4, 4, FREE, FREE])  # ground, a car, free above
    relabel = torch.arange(18)
    relabel[4], relabel[7] = 7, 4  # car <-> pedestrian
    assert LowTrustWorld(relabel, -1).apply(column).tolist() == [11, 7, 7, FREE, FREE, FREE]
    assert LowTrustWorld(relabel, 2).apply(column).tolist() == [11, 11, 11, 11, 7, 7]
    assert LowTrustWorld(relabel, 0).apply(column[None])[0].tolist() == [11, 11, 7, 7, FREE, FREE]


def test_low_trust_windows_disguise_what_the_fusion_reads(trained: Path, dataset: Path) -> None:
    from fsfnet.data.loader import collate
    from fsfnet.train.low_trust import low_trust_world
    from fsfnet.train.stages import FusionStage

    model = FSFNet.load(trained / "predictor" / "best.pt", "cpu")
    windows = OccWindows(dataset, "train", grid=GRID)
    batch = collate([windows[0], windows[1]])
    history, future = batch["history"].long(), batch["future"].long()
    keys = zip(batch["scene"], batch["start"].tolist(), strict=True)
    worlds = [low_trust_world((scene, start)) for scene, start in keys]
    disguised = torch.stack([worlds[i].apply(history[i]) for i in range(2)])
    with torch.no_grad():
        expected, clean = model.vq_forecast(disguised), model.vq_forecast(history)
    true_bev = torch.from_numpy(model.bev_forecast(batch["history"].numpy())).long()
    stage = FusionStage(model, torch.device("cpu"))
    assert stage.low_trust_share == 0.25  # the tiny preset's; the paper's is off
    assert FSFNetConfig.preset("paper").train.low_trust_share == 0.0
    stage.low_trust_share = 1.0
    for _ in range(2):  # computed, then from the per-window caches
        inputs = stage.inputs(batch)  # "world": everything the fusion reads is disguised
        assert torch.equal(inputs["vq_probs"], expected)
        bev = model.bev_forecast(disguised.to(torch.uint8).numpy())
        assert torch.equal(inputs["bev_labels"], torch.from_numpy(bev).long())
        assert torch.equal(
            inputs["target"], torch.stack([worlds[i].apply(future[i]) for i in (0, 1)])
        )
    assert not torch.equal(expected, clean)
    stage.relabel_world = False  # "vq": only VQ-Mamba's input, the BEV flow and target true
    inputs = stage.inputs(batch)
    assert torch.equal(inputs["vq_probs"], expected)
    assert torch.equal(inputs["bev_labels"], true_bev) and torch.equal(inputs["target"], future)
    assert torch.equal(stage._inputs(batch, low_trust=False)["vq_probs"], clean)  # validation


def test_fusion_with_trust_maps_trains_and_reads_what_inference_computes(
    trained: Path, dataset: Path, tmp_path: Path
) -> None:
    from fsfnet.data.loader import collate
    from fsfnet.train.stages import FusionStage

    out = tmp_path / "run"
    for stage in ("tokenizer", "predictor"):
        shutil.copytree(trained / stage, out / stage)
    args = ["train", "--data", str(dataset), "--stage", "fusion", "--out", str(out), *SMALL]
    args += ["--set", "fusion.quality_inputs=true", "--set", "train.fusion.steps=2"]
    assert main(args) == 0
    model = FSFNet.load(out / "fusion" / "best.pt", "cpu")
    assert model.cfg.fusion.quality_inputs
    batch = collate([OccWindows(dataset, "train", grid=GRID)[0]])
    stage = FusionStage(model, torch.device("cpu"))
    for _ in range(2):  # computed, then from the per-window caches
        quality = stage.inputs(batch)["quality"]
        _, expected = model.vq_forecast_with_quality(batch["history"])
        assert expected is not None and quality.shape == (1, 4, 2, *GRID[:2])
        torch.testing.assert_close(quality, expected, atol=1e-3, rtol=0)  # cached as float16
    labels = model.forecast(batch["history"].numpy())
    assert labels.shape == (1, 4, *GRID)


def test_the_fusion_stage_sets_its_trust_floor_from_the_training_windows(
    trained: Path, dataset: Path
) -> None:
    model = FSFNet.load(trained / "fusion" / "best.pt", "cpu")
    margin = model.cfg.fusion.trust_floor_margin
    assert margin == 0.01  # the tiny preset's
    windows = OccWindows(dataset, "train", grid=GRID)
    lowest = 1.0
    for i in range(len(windows)):
        _, quality = model.vq_forecast_with_quality(torch.from_numpy(windows[i]["history"])[None])
        assert quality is not None
        q = quality[0].numpy()  # (F, 2, X, Y)
        covered = q[:, 0] > 0.5
        lowest = min(lowest, float((q[:, 1] * covered).sum() / covered.sum()))
    floor = model.cfg.fusion.trust_floor
    assert floor == pytest.approx(lowest - margin, abs=2e-3)  # maps cached as float16
    derived = [r for r in _log(trained) if r.get("event") == "derived"]
    assert [r["fusion.trust_floor"] for r in derived] == [floor]


def test_validation_forecasts_an_untrusted_window_as_inference_does(
    trained: Path, dataset: Path
) -> None:
    from fsfnet.data.loader import collate
    from fsfnet.metrics import OccupancyMetrics
    from fsfnet.train.stages import FusionStage

    model = FSFNet.load(trained / "fusion" / "best.pt", "cpu")
    model.cfg.fusion.trust_floor = 1.0  # every window untrusted: BEV flow and the band fill
    windows = OccWindows(dataset, "val", grid=GRID)
    batch = collate([windows[i] for i in range(len(windows))])
    # the ego of these scenes stands still: a history that drives 2 cells a frame instead,
    # so that the forecast has a band entering the grid
    still = batch["history"][:, :1].clone()
    moving = torch.full_like(batch["history"], 17)
    for t in range(moving.shape[1]):
        moving[:, t, : GRID[0] - 2 * t] = still[:, 0, 2 * t :]
    batch["history"] = moving
    stage = FusionStage(model, torch.device("cpu"))
    with torch.no_grad():  # as the trainer validates
        scores = stage.validate(stage.module.eval(), [batch])
    metrics = OccupancyMetrics(horizons=4)
    metrics.update(torch.from_numpy(model.forecast(batch["history"].numpy())), batch["future"])
    expected = np.mean([h.miou for h in metrics.compute().horizons])
    assert scores["miou"] == pytest.approx(expected, abs=1e-6)


def test_the_planning_head_keeps_its_best_validated_weights(trained: Path, dataset: Path) -> None:
    from fsfnet.data.loader import collate
    from fsfnet.train.stages import FusionStage

    model = FSFNet.load(trained / "fusion" / "best.pt", "cpu")
    assert FSFNetConfig.preset("tiny").train.planning_keep_best
    model.cfg.train.planning_keep_best = True
    windows = OccWindows(dataset, "val", grid=GRID)
    batches = [collate([windows[i] for i in range(len(windows))])]
    stage = FusionStage(model, torch.device("cpu"))
    with torch.no_grad():  # as the trainer validates
        first = stage.validate(stage.module, batches)
    assert first["planning_l2"] == first["planning_l2_trained"]
    kept = {k: v.clone() for k, v in model.planning.state_dict().items()}
    with torch.no_grad():  # a step that made the head worse: every weight scrambled
        for p in model.planning.parameters():
            p.add_(torch.randn_like(p))
        worse = stage.validate(stage.module, batches)
    assert worse["planning_l2_trained"] > first["planning_l2"]
    assert worse["planning_l2"] == first["planning_l2"]  # it went back
    for name, value in model.planning.state_dict().items():
        assert torch.equal(value, kept[name]), name
    # the fusion's own scores are those of the weights it was validated with, untouched
    assert worse["miou"] == first["miou"]
    # a resumed run holds the head its checkpoint kept, at the L2 the checkpoint records
    stage.resumed({"planning_l2": first["planning_l2"] / 2})
    with torch.no_grad():
        for p in model.planning.parameters():
            p.add_(torch.randn_like(p))
        again = stage.validate(stage.module, batches)
    assert again["planning_l2"] == first["planning_l2"] / 2
    for name, value in model.planning.state_dict().items():
        assert torch.equal(value, kept[name]), name
    # a head better by less than the margin does not replace the kept one; one clearly better
    # does, if it also beats its extrapolation window by window, not on average alone
    from fsfnet.train.stages import PLANNING_KEEP_MARGIN, PLANNING_SIGNIFICANCE, _gain_t

    assert 0 < PLANNING_KEEP_MARGIN < 0.1 and PLANNING_SIGNIFICANCE >= 2
    start = np.full(10, 0.6)  # the extrapolation's L2 in ten windows
    stage.resumed({"planning_l2": 0.5})
    stage_state = {k: v.clone() for k, v in model.planning.state_dict().items()}
    with torch.no_grad():
        for p in model.planning.parameters():
            p.add_(1.0)
    slightly = np.full(10, 0.5 * (1 - PLANNING_KEEP_MARGIN / 2))
    assert stage._keep_best_planning(slightly, start) == 0.5
    assert all(torch.equal(v, stage_state[k]) for k, v in model.planning.state_dict().items())
    # 10 % lower than the kept head and better than the extrapolation on average, but from
    # two windows 1.55 m better while the other eight are 0.05 m worse: t = 1.3
    hard = np.array([2.0, 2.0] + [0.4] * 8)  # the extrapolation fails in two windows
    lucky = np.full(10, 0.45)
    assert lucky.mean() < 0.5 * (1 - PLANNING_KEEP_MARGIN) < hard.mean()
    assert 0 < _gain_t(hard - lucky) < PLANNING_SIGNIFICANCE
    assert stage._keep_best_planning(lucky, hard) == 0.5
    assert all(torch.equal(v, stage_state[k]) for k, v in model.planning.state_dict().items())
    with torch.no_grad():
        for p in model.planning.parameters():
            p.add_(1.0)
    trained_now = {k: v.clone() for k, v in model.planning.state_dict().items()}
    clearly = np.linspace(0.40, 0.44, 10)  # better in every window
    assert _gain_t(start - clearly) > PLANNING_SIGNIFICANCE
    assert stage._keep_best_planning(clearly, start) == pytest.approx(0.42)
    assert all(torch.equal(v, trained_now[k]) for k, v in model.planning.state_dict().items())
    assert stage._keep_best_planning(slightly, start) == pytest.approx(0.42)  # kept: these
    assert _gain_t(np.array([0.3])) == 0.0  # one window tells nothing
    # ten overlapping windows of one stretch that gain 0.5 m and ten of another that lose
    # 0.1 m: significant as twenty windows, not as the two stretches they are
    stretches = np.array([0.5] * 10 + [-0.1] * 10)
    assert _gain_t(stretches) > PLANNING_SIGNIFICANCE > _gain_t(stretches, block=10) > 0


def test_a_past_pose_model_trains_on_the_poses_and_keeps_its_stages_on_them(
    trained: Path, dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from fsfnet.data.loader import collate
    from fsfnet.train.stages import FusionStage, PredictorStage

    model = FSFNet.load(trained / "fusion" / "best.pt", "cpu")
    model.cfg.data.past_poses = True
    batch = collate([OccWindows(dataset, "train", grid=GRID)[i] for i in range(2)])
    past = batch["rel_motion"].numpy()[:, :3]
    history = batch["history"].long()
    inputs = FusionStage(model, torch.device("cpu")).inputs(batch)
    bev = model.bev_forecast(batch["history"].numpy(), past_motion=past)
    assert torch.equal(inputs["bev_labels"], torch.from_numpy(bev).long())
    _, quality = model.vq_forecast_with_quality(history, past)
    torch.testing.assert_close(inputs["quality"], quality, atol=1e-3, rtol=0)
    codes, _ = PredictorStage(model, torch.device("cpu"))._window_codes(batch)
    expected, _ = model.vq.target_codes(history, batch["future"].long(), past)
    assert torch.equal(codes["history_codes"].long(), expected["history_codes"])
    # a stage does not start from one trained on another ego motion
    out = tmp_path / "mixed"
    for stage in ("tokenizer", "predictor"):
        shutil.copytree(trained / stage, out / stage)
    args = ["train", "--data", str(dataset), "--stage", "fusion", "--out", str(out), *SMALL]
    assert main([*args, "--set", "data.past_poses=true"]) == 2
    assert "data.past_poses=False" in capsys.readouterr().err
