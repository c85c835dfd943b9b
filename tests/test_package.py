"""The package imports, its CLI answers, and the config round-trips."""

from __future__ import annotations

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
