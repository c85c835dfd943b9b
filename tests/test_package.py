"""The package imports, its CLI answers, and the config round-trips."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

import fsfnet
from fsfnet.cli import main
from fsfnet.config import FSFNetConfig


def test_errors_are_value_errors() -> None:
    assert issubclass(fsfnet.InputError, ValueError)
    assert issubclass(fsfnet.InputError, fsfnet.FsfnetError)


@pytest.mark.parametrize("name", ["paper", "tiny"])
def test_preset_round_trips_through_dict(name: str) -> None:
    config = FSFNetConfig.preset(name)
    assert FSFNetConfig.from_dict(config.to_dict()) == config


def test_unknown_preset_is_refused() -> None:
    with pytest.raises(fsfnet.InputError, match="preset"):
        FSFNetConfig.preset("huge")


def test_override_changes_one_field() -> None:
    config = FSFNetConfig.preset("tiny").override(["data.history=5"])
    assert config.data.history == 5
    with pytest.raises(fsfnet.InputError):
        config.override(["data.nonsense=1"])


def test_cli_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert fsfnet.__version__ in capsys.readouterr().out


def test_override_values_are_type_checked() -> None:
    config = FSFNetConfig.preset("tiny")
    with pytest.raises(fsfnet.InputError, match=r"data\.grid"):
        config.override(["data.grid=5"])
    with pytest.raises(fsfnet.InputError, match=r"data\.history"):
        config.override(["data.history=four"])
    assert config.override(["data.grid=[64, 64, 16]"]).data.grid == (64, 64, 16)


def test_cli_reports_file_errors_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    code = main(["synth", "--out", str(blocker / "data"), "--scenes", "1", "--frames", "8"])
    err = capsys.readouterr().err
    assert code == 2
    assert "error" in err and "Traceback" not in err


def test_a_config_of_the_earlier_layout_reads_as_the_same_config() -> None:
    # Written by `fsfnet demo` before the stage schedules were dataclasses and the sizes
    # that follow from others (tokenizer.height, predictor.history ...) left the parts.
    from fsfnet.config import FSFNetConfig, StageSchedule

    old = FSFNetConfig.load(Path(__file__).parent / "fixtures/config-before-stage-schedules.json")
    assert old.train.tokenizer == StageSchedule(epochs=1000, steps=200, lr=0.002)
    assert old.train.predictor == StageSchedule(1000, 100, 0.002, fast_lr_scale=30.0)
    assert old.train.fusion == StageSchedule(1000, 100, 0.003, fast_lr_scale=10.0, val_steps=20)
    assert (old.data.grid, old.train.val_batches, old.train.batch_size) == ((64, 64, 16), 3, 2)
    assert "height" not in old.to_dict()["tokenizer"]
    assert FSFNetConfig.from_dict(old.to_dict()) == old
    # the flat names still work on the command line; the derived sizes say where they come from
    tiny = FSFNetConfig.preset("tiny")
    assert tiny.override(["train.fusion_lr=5e-4"]).train.fusion.lr == 5e-4
    assert tiny.override(["train.fusion.lr=5e-4"]).train.fusion.lr == 5e-4
    with pytest.raises(fsfnet.InputError, match=r"follows data\.grid"):
        tiny.override(["tokenizer.height=8"])
    with pytest.raises(fsfnet.InputError, match="group of fields"):
        tiny.override(["train.fusion=1"])
    with pytest.raises(fsfnet.InputError, match=r"train\.fusion\.lr must be > 0"):
        tiny.override(["train.fusion.lr=0"])
    with pytest.raises(fsfnet.InputError, match=r"train\.<stage>\.epochs must be in"):
        StageSchedule(epochs=-1)
    with pytest.raises(fsfnet.InputError, match=r"data\.history must be >= 2"):
        tiny.override(["data.history=1"])
    with pytest.raises(fsfnet.InputError, match=r"data\.future must not exceed"):
        tiny.override(["data.future=9"])
    with pytest.raises(fsfnet.InputError, match=r"train\.fusion must be a StageSchedule"):
        dataclasses.replace(tiny.train, fusion=1)
    stored = old.to_dict()
    stored["tokenizer"]["height"] = 8  # an earlier config whose stored size disagrees
    with pytest.raises(fsfnet.InputError, match=r"tokenizer\.height = 8 disagrees"):
        FSFNetConfig.from_dict(stored)
    both = old.to_dict()
    both["train"]["fusion_lr"] = 0.1
    with pytest.raises(fsfnet.InputError, match="gives both"):
        FSFNetConfig.from_dict(both)
