"""Nothing lost, nothing silent: reruns, overwrites, failed writes and half-trained checkpoints.

Training runs through the CLI on a tiny synthetic dataset (32 x 32 x 16, one step per epoch).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from fsfnet.cli import main
from fsfnet.data.synth import generate
from fsfnet.errors import CheckpointError, InputError
from fsfnet.evaluate.methods import build_method
from fsfnet.models.fsfnet import FSFNet
from fsfnet.train import checkpoint as checkpoint_module
from fsfnet.train.checkpoint import load_checkpoint, load_weights

GRID = (32, 32, 16)
SMALL = ["--preset", "tiny", "--set", f"data.grid={list(GRID)}", "--set", "train.val_batches=1"]
SMALL += ["--set", "train.log_every=1", "--set", "train.warmup_steps=0", "--device", "cpu"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    return generate(root, scenes=2, frames=9, seed=3, grid=GRID, split_val=1, progress=False)


def _train(dataset: Path, out: Path, *extra: str, stage: str = "tokenizer") -> int:
    args = ["train", "--data", str(dataset), "--stage", stage, "--out", str(out), *SMALL]
    return main([*args, *extra])


def _names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def _log(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_overwrite_starts_from_an_empty_stage_folder(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert (
        _train(dataset, out, "--set", "train.tokenizer.epochs=4", "--set", "train.keep_epochs=3")
        == 0
    )
    assert _names(out / "tokenizer") == [
        "best.pt",
        "epoch-002.pt",
        "epoch-003.pt",
        "epoch-004.pt",
        "last.pt",
    ]
    # a shorter run over it: only its own files are left, none of the old run's epochs
    assert _train(dataset, out, "--overwrite", "--set", "train.tokenizer.epochs=1") == 0
    assert _names(out / "tokenizer") == ["best.pt", "epoch-001.pt", "last.pt"]
    for name in ("best.pt", "last.pt"):
        assert load_checkpoint(out / "tokenizer" / name)["step"] == 1
    assert max(r["step"] for r in _log(out)) == 1  # the old run's log lines went with it


def test_a_failed_write_is_one_clear_error_and_resume_finds_the_intact_checkpoint(
    dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "run"
    real_save = torch.save
    calls = {"n": 0}

    def disk_fills_up(payload: object, handle: object) -> None:
        calls["n"] += 1
        if calls["n"] > 3:  # epoch 1 (epoch file, last, best) is written, then the disk is full
            handle.write(b"partial")  # type: ignore[attr-defined]
            raise RuntimeError("[enforce fail at inline_container.cc] . PytorchStreamWriter failed")
        real_save(payload, handle)  # type: ignore[arg-type]

    monkeypatch.setattr(checkpoint_module.torch, "save", disk_fills_up)
    assert _train(dataset, out, "--set", "train.tokenizer.epochs=3") == 2
    err = capsys.readouterr().err
    assert "cannot write checkpoint" in err and "epoch-002.pt" in err and "Traceback" not in err
    assert not list((out / "tokenizer").glob("*.tmp"))  # no partial file is left
    monkeypatch.setattr(checkpoint_module.torch, "save", real_save)
    # last.pt lost as well (say, to a crash): resume takes the newest intact checkpoint
    (out / "tokenizer" / "last.pt").unlink()
    (out / "tokenizer" / "epoch-002.pt").write_bytes(b"damaged")
    assert _train(dataset, out, "--resume") == 0
    assert load_checkpoint(out / "tokenizer" / "last.pt")["step"] == 3
    resume = [r for r in _log(out) if r.get("event") == "resume"]
    assert resume[0]["step"] == 1 and resume[0]["from"].endswith("epoch-001.pt")


def test_an_unwritable_out_fails_before_training(dataset: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    with pytest.raises(CheckpointError, match="cannot write into"):
        checkpoint_module.check_writable(blocker / "run")
    assert _train(dataset, blocker / "run") == 2


def test_a_run_that_fails_before_its_first_checkpoint_leaves_nothing(
    dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from fsfnet.errors import TrainingError
    from fsfnet.train.trainer import Trainer

    def diverges(self: Trainer, *args: object, **kwargs: object) -> None:
        self.log.write({"stage": "tokenizer", "split": "train", "step": 1, "loss": math.nan})
        raise TrainingError("tokenizer loss is nan at step 1")

    monkeypatch.setattr(Trainer, "fit", diverges)
    out = tmp_path / "run"
    assert _train(dataset, out) == 2
    assert not (out / "config.json").exists() and not (out / "metrics.jsonl").exists()


def test_a_checkpoint_says_which_stages_it_holds_trained(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "run"
    steps = ["--set", "train.tokenizer.steps=1", "--set", "train.predictor.steps=1"]
    assert _train(dataset, out, *steps, stage="tokenizer") == 0
    tokenizer = str(out / "tokenizer" / "best.pt")
    for method in ("fsfnet", "vq-mamba"):
        with pytest.raises(InputError, match=f"method '{method}' needs the"):
            build_method(method, tokenizer)
    args = ["eval", "--data", str(dataset), "--method", "fsfnet", "--checkpoint", tokenizer]
    assert main([*args, "--limit", "1"]) == 2
    assert "holds only the stage(s) tokenizer trained" in capsys.readouterr().err
    assert _train(dataset, out, *steps, stage="predictor") == 0
    predictor = str(out / "predictor" / "best.pt")
    assert build_method("vq-mamba", predictor).name == "vq-mamba"
    with pytest.raises(InputError, match="needs the fusion stage"):
        build_method("fsfnet", predictor)
    assert build_method("bevflow", predictor).name == "bevflow"  # needs no weights


def test_nan_weights_are_refused_on_load(tmp_path: Path) -> None:
    from fsfnet.config import FSFNetConfig

    model = FSFNet(FSFNetConfig.preset("tiny").override([f"data.grid={list(GRID)}"]))
    name = next(k for k, v in model.state_dict().items() if v.is_floating_point())
    with torch.no_grad():
        model.state_dict()[name].view(-1)[0] = math.nan
    path = tmp_path / "nan.pt"
    model.save(path, stage="fusion")
    with pytest.raises(CheckpointError, match=f"NaN or inf weights \\({name}"):
        FSFNet.load(path)
    with pytest.raises(CheckpointError, match="NaN or inf"):
        load_weights(model, torch.load(path, weights_only=True), path)


def test_a_folder_given_as_a_checkpoint_is_named_as_a_folder(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="is a folder"):
        FSFNet.load(tmp_path)
    with pytest.raises(CheckpointError, match="is a folder"):
        load_checkpoint(tmp_path)


def test_a_demo_rerun_keeps_the_earlier_model_unless_told(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from fsfnet.demo import _check_earlier_run

    out = tmp_path / "demo"
    best = out / "train" / "tokenizer" / "best.pt"
    best.parent.mkdir(parents=True)
    best.write_bytes(b"an earlier, longer demo's model")
    assert main(["demo", "--out", str(out), "--minutes", "1"]) == 2
    assert "--overwrite replaces them" in capsys.readouterr().err
    assert best.read_bytes() == b"an earlier, longer demo's model"
    assert not (out / "data").exists()  # refused before anything was written
    (out / "pictures").mkdir()
    (out / "pictures" / "old-0.png").write_bytes(b"png")
    _check_earlier_run(out, overwrite=True, ablation_names=())  # the training empties the stages
    assert not list((out / "pictures").iterdir())
