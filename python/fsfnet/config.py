"""FSF-Net configuration: one dataclass per part, composed here, with named presets.

``FSFNetConfig.preset("paper")`` is the paper's configuration, ``"tiny"`` trains on a CPU
in minutes. Each part's dataclass lives next to the code that uses it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fsfnet.errors import InputError
from fsfnet.models.fusion import FusionConfig
from fsfnet.models.planning import PlanningConfig
from fsfnet.models.predictor import PredictorConfig
from fsfnet.models.tokenizer import TokenizerConfig
from fsfnet.train.config import TrainConfig

PRESETS = ("paper", "tiny")


@dataclass
class DataConfig:
    history: int = 4  # input frames (paper: 4; OccWorld protocol: 5)
    future: int = 4  # forecast frames (paper: 4; OccWorld protocol: 6)
    grid: tuple[int, int, int] = (200, 200, 16)

    @classmethod
    def paper(cls) -> DataConfig:
        return cls()

    @classmethod
    def tiny(cls) -> DataConfig:
        return cls()


@dataclass
class FSFNetConfig:
    data: DataConfig = field(default_factory=DataConfig)
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    planning: PlanningConfig = field(default_factory=PlanningConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    @classmethod
    def preset(cls, name: str) -> FSFNetConfig:
        if name not in PRESETS:
            raise InputError(f"preset must be one of {PRESETS}, got {name!r}")
        return cls(**{part: getattr(kind, name)() for part, kind in _PART_TYPES.items()})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FSFNetConfig:
        return _from_dict(cls, data, "config")

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> FSFNetConfig:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise InputError(f"cannot read config file {path}: {err}") from err
        return cls.from_dict(data)

    def override(self, assignments: list[str]) -> FSFNetConfig:
        """Apply ``part.field=value`` assignments (value parsed as JSON when it can be)."""
        data = self.to_dict()
        for item in assignments:
            key, sep, raw = item.partition("=")
            part, dot, name = key.partition(".")
            if not sep or not dot or part not in data or name not in data[part]:
                raise InputError(
                    f"override must be part.field=value with a known field, got {item!r}"
                )
            try:
                value = json.loads(raw)
            except json.JSONDecodeError:
                value = raw
            data[part][name] = value
        return self.from_dict(data)


_PART_TYPES: dict[str, type] = {
    "data": DataConfig,
    "tokenizer": TokenizerConfig,
    "predictor": PredictorConfig,
    "fusion": FusionConfig,
    "planning": PlanningConfig,
    "train": TrainConfig,
}


def _from_dict(cls: type, data: dict[str, Any], where: str) -> Any:
    if not isinstance(data, dict):
        raise InputError(f"{where} must be a mapping, got {type(data).__name__}")
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(known)
    if unknown:
        raise InputError(f"unknown keys in {where}: {sorted(unknown)}")
    values: dict[str, Any] = {}
    for name, value in data.items():
        part = _PART_TYPES.get(name) if cls is FSFNetConfig else None
        if part is not None:
            values[name] = _from_dict(part, value, f"{where}.{name}")
        else:
            values[name] = _checked(value, _default_of(known[name]), f"{where}.{name}")
    return cls(**values)


def _default_of(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _checked(value: Any, default: Any, where: str) -> Any:
    """``value`` converted to the kind of ``default`` (bool, int, float, str, tuple)."""
    if default is None:
        return tuple(value) if isinstance(value, list) else value
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(default, str):
        ok = isinstance(value, str)
    elif isinstance(default, tuple):
        ok = isinstance(value, (list, tuple))
        if ok and default:
            value = tuple(_checked(v, default[0], where) for v in value)
    else:
        ok = True
    if not ok:
        raise InputError(
            f"{where} must be a {type(default).__name__} like {default!r}, got {value!r}"
        )
    return value
