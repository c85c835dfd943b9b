"""FSF-Net configuration: one dataclass per part, composed here, with named presets.

``FSFNetConfig.preset("paper")`` is the paper's configuration, ``"tiny"`` trains on a CPU
in minutes. Each model part's dataclass lives next to the code that uses it; the data and
training parts live here. Sizes that follow from others are not fields: the grid's Z, the
history and future lengths come from ``data``, the predictor's codebook from the tokenizer's,
the planning head's input width from the fusion's (see ``FSFNet``). Every dataclass checks
its values when it is made, so a config that exists is a valid one; change one with
``dataclasses.replace`` in code or ``override(["part.field=value"])`` from a command line.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fsfnet.errors import InputError
from fsfnet.models.fusion import FusionConfig
from fsfnet.models.planning import PlanningConfig
from fsfnet.models.predictor import PredictorConfig
from fsfnet.models.tokenizer import TokenizerConfig

PRESETS = ("paper", "tiny")
STAGES = ("tokenizer", "predictor", "fusion")  # the training stages, in order
MAX_COUNT = 10**9  # epochs or steps beyond any run (larger ones overflow the schedule)
SCHEDULES = ("cosine", "constant")
_SOME_STAGE = "train.<stage>"  # how a schedule names itself in errors before it has a place


@dataclass
class DataConfig:
    history: int = 4  # input frames (paper: 4; OccWorld protocol: 5)
    future: int = 4  # forecast frames (paper: 4; OccWorld protocol: 6)
    grid: tuple[int, int, int] = (200, 200, 16)
    # Beyond the paper: the model reads the window's past ego poses (``rel_motion`` of the
    # history, which a vehicle always knows) and extrapolates them at constant acceleration
    # (fsfnet.ego_motion) as the ego motion of its BEV-flow input and of the predictor's
    # ego alignment. False: the paper's estimate from the frames, repeated.
    past_poses: bool = False

    def __post_init__(self) -> None:
        grid = self.grid
        if not isinstance(grid, tuple) or not all(isinstance(g, int) for g in grid):
            raise InputError(f"data.grid must be a tuple of three ints (X, Y, Z), got {grid!r}")
        if not isinstance(self.history, int) or not isinstance(self.future, int):
            raise InputError(f"data.history and data.future must be ints, got {self!r}")
        if self.history < 2 or self.future < 1:
            raise InputError(
                f"data.history must be >= 2 and data.future >= 1, got {self.history}, {self.future}"
            )
        if len(self.grid) != 3 or min(self.grid) < 1:
            raise InputError(f"data.grid must be three sizes >= 1 (X, Y, Z), got {self.grid!r}")

    @classmethod
    def paper(cls) -> DataConfig:
        return cls()

    @classmethod
    def tiny(cls) -> DataConfig:
        return cls(past_poses=True)


@dataclass
class StageSchedule:
    """How long and how fast one training stage runs."""

    # The stage stops after its epochs, or earlier after its steps (optimizer steps; 0 = no
    # step limit).
    epochs: int = 200
    steps: int = 0
    lr: float = 1e-3  # peak learning rate of AdamW (OccWorld: 1e-3)
    # The stage's fast parameters learn at this multiple of ``lr``: the predictor's copy
    # bonus (one logit per future frame, starting at predictor.copy_prior, several nats; at
    # 1x it moves ~0.3 nat in 150 steps and the predictor stays a copy of its input), the
    # fusion's gate, class-weight and skip-scale tables (a gate logit must travel several
    # units to switch sources, which Adam's ~lr-sized steps take thousands of steps to do).
    # The tokenizer has none.
    fast_lr_scale: float = 1.0
    # Also validate every N optimizer steps inside an epoch, updating best.pt only (0: off):
    # the demo's time-limited fusion is shorter than an epoch.
    val_steps: int = 0
    # best.pt is replaced only by a validation score more than this above the best so far
    # (in the stage's score's units: mIoU points for the fusion). 0: by any gain. A small
    # validation split scores a step that learned nothing a few thousandths of a point
    # above the start by chance, and the test scenes then pay for it.
    keep_margin: float = 0.0

    def __post_init__(self) -> None:
        self.check(_SOME_STAGE)

    def check(self, where: str) -> None:
        """Raise :class:`InputError` naming the first bad field as ``where.field``."""
        for name in ("epochs", "steps"):
            value = getattr(self, name)
            if not 0 <= value <= MAX_COUNT:
                raise InputError(f"{where}.{name} must be in [0, {MAX_COUNT}], got {value!r}")
        if not self.lr > 0:
            raise InputError(f"{where}.lr must be > 0, got {self.lr!r}")
        for name in ("fast_lr_scale", "val_steps", "keep_margin"):
            if getattr(self, name) < 0:
                raise InputError(f"{where}.{name} must be >= 0, got {getattr(self, name)!r}")


@dataclass
class TrainConfig:
    """The three stages' schedules and what they share.

    The paper keeps "the learning rate and optimizer ... of previous work" (OccWorld): AdamW,
    lr 1e-3, weight decay 0.01, a warm-up then cosine decay, gradient clipping, batch size 1.
    """

    # OccWorld trains its VQ-VAE and its world model for 200 epochs each; the fusion starts
    # from two good coarse forecasts.
    tokenizer: StageSchedule = field(default_factory=StageSchedule)
    predictor: StageSchedule = field(default_factory=StageSchedule)
    fusion: StageSchedule = field(default_factory=lambda: StageSchedule(epochs=24))
    batch_size: int = 1  # per process; the paper trains with batch size 1
    weight_decay: float = 0.01
    warmup_steps: int = 1000  # linear warm-up to the peak (at most a tenth of a stage's steps)
    schedule: str = "cosine"  # "cosine" (to min_lr_ratio * lr at the last step) or "constant"
    min_lr_ratio: float = 1e-3
    grad_clip: float = 1.0  # max global gradient norm; 0 disables clipping
    amp: bool = True  # mixed precision (bfloat16, or float16 + loss scaling), CUDA only
    workers: int = 2  # DataLoader worker processes per training process
    # The planning head trains in the fusion stage on its L2 loss (m^2) times this weight.
    planning_weight: float = 1.0
    # True: the planning loss does not reach the fusion network through the shared features,
    # so the trajectory cannot trade occupancy quality for itself (the head still reads them).
    planning_detach: bool = True
    # Beyond the paper: the planning head keeps its weights of the lowest validation L2 so far
    # (after a validation that did not score 2 % lower, or did not beat the extrapolation it
    # corrects by two standard errors of the per-window gain, it goes back to them), so it
    # never holds weights worse on validation than where it started (constant acceleration):
    # best.pt has its best up to the fusion's best step, last.pt its best of the run.
    # False: the weights it trained.
    planning_keep_best: bool = True
    # Beyond the paper: the share of the fusion's training windows, drawn anew at each visit,
    # that are low-trust windows, their world disguised (fixed per window: 0-3 pairs of
    # classes swapped, the world moved -2..2 voxel levels up or down) in what VQ-Mamba reads,
    # and with low_trust_relabel="world" also in the BEV-flow input and the target. The BEV
    # flow, which reads the heights (and, per object, which classes may move), forecasts it
    # as any world there (a mover relabelled static stays put); VQ-Mamba, which never saw such a
    # world, codes and forecasts it badly. The fusion learns to fall back to BEV flow where
    # its trust maps (fusion.quality_inputs) say VQ-Mamba fails, and ("world") to keep the
    # input's labels and heights rather than what a town usually looks like. 0: off (paper).
    low_trust_share: float = 0.0
    low_trust_relabel: str = "world"  # "world" or "vq" (VQ-Mamba's input only)
    val_every: int = 1  # validate (and keep a checkpoint) every N epochs
    # epoch-NNN.pt files kept per stage, the newest (0: every one); best.pt and last.pt stay.
    # A paper-preset checkpoint is tens of MB and a stage has up to 200 epochs.
    keep_epochs: int = 5
    val_batches: int = 0  # validation batches per run; 0 = the whole split
    log_every: int = 10  # optimizer steps between lines of the metrics log
    seed: int = 0

    def __post_init__(self) -> None:
        for stage in STAGES:
            schedule = getattr(self, stage)
            if not isinstance(schedule, StageSchedule):
                raise InputError(f"train.{stage} must be a StageSchedule, got {schedule!r}")
            schedule.check(f"train.{stage}")
        for name in ("batch_size", "val_every", "log_every"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"train.{name} must be >= 1, got {getattr(self, name)!r}")
        for name in (
            "warmup_steps",
            "keep_epochs",
            "workers",
            "val_batches",
            "grad_clip",
            "weight_decay",
            "planning_weight",
        ):
            if getattr(self, name) < 0:
                raise InputError(f"train.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.low_trust_relabel not in ("world", "vq"):
            raise InputError(
                f"train.low_trust_relabel must be 'world' or 'vq', got {self.low_trust_relabel!r}"
            )
        if not 0 <= self.low_trust_share <= 1:
            raise InputError(f"train.low_trust_share must be in [0, 1], got {self.low_trust_share}")
        if not 0 <= self.seed < 2**63:
            raise InputError(f"train.seed must be in [0, 2**63), got {self.seed!r}")
        if self.schedule not in SCHEDULES:
            raise InputError(f"train.schedule must be one of {SCHEDULES}, got {self.schedule!r}")

    def stage(self, name: str) -> StageSchedule:
        """The schedule of stage ``name`` (one of :data:`STAGES`)."""
        if name not in STAGES:
            raise InputError(f"stage must be one of {STAGES}, got {name!r}")
        schedule: StageSchedule = getattr(self, name)
        return schedule

    @classmethod
    def paper(cls) -> TrainConfig:
        return cls()

    @classmethod
    def tiny(cls) -> TrainConfig:
        # small models on few samples tolerate (and need) a larger step
        return cls(
            tokenizer=StageSchedule(epochs=8, lr=2e-3),
            predictor=StageSchedule(epochs=8, lr=2e-3, fast_lr_scale=30.0),
            # keep_margin: the demo validates on 12 windows of one scene
            fusion=StageSchedule(epochs=4, lr=3e-3, fast_lr_scale=10.0, keep_margin=0.1),
            batch_size=2,
            warmup_steps=20,
            workers=0,  # loading a small grid is cheaper than a worker process on 2 cores
            val_batches=8,
            log_every=5,
            low_trust_share=0.25,
        )


@dataclass
class FSFNetConfig:
    data: DataConfig = field(default_factory=DataConfig)
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    planning: PlanningConfig = field(default_factory=PlanningConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        for part, kind in _PART_TYPES.items():
            if not isinstance(getattr(self, part), kind):
                raise InputError(f"{part} must be a {kind.__name__}, got {getattr(self, part)!r}")
        if self.data.future > min(self.fusion.horizons, self.planning.horizons):
            raise InputError("data.future must not exceed fusion.horizons and planning.horizons")
        if self.data.history > self.planning.max_history:
            raise InputError("data.history must not exceed planning.max_history")

    def check(self) -> None:
        """Validate again, every part included: a config whose fields were assigned after
        it was made (the dataclasses are not frozen) is checked where it is used."""
        for part in _PART_TYPES:
            getattr(self, part).__post_init__()
        self.__post_init__()

    @classmethod
    def preset(cls, name: str) -> FSFNetConfig:
        if name not in PRESETS:
            raise InputError(f"preset must be one of {PRESETS}, got {name!r}")
        return cls(**{part: getattr(kind, name)() for part, kind in _PART_TYPES.items()})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FSFNetConfig:
        """The config of :meth:`to_dict` (also of a checkpoint written before the derived
        sizes left the parts and the stage schedules became one dataclass each)."""
        upgraded, derived = _upgrade(data)
        cfg: FSFNetConfig = _from_dict(cls, upgraded, "config")
        for key, value in derived.items():
            source, read = _DERIVED[key]
            if value != read(cfg):
                raise InputError(
                    f"{key} = {value!r} disagrees with {source} ({read(cfg)!r}), "
                    "which it now follows"
                )
        return cfg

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
        """Apply ``part.field=value`` assignments, the value parsed as JSON when it can be
        (``train.fusion.lr=5e-4``; ``train.fusion_lr=5e-4`` is read the same)."""
        data = self.to_dict()
        for item in assignments:
            key, sep, raw = item.partition("=")
            path = _OLD_TRAIN_KEYS.get(key, key).split(".")
            if key in _DERIVED:
                raise InputError(f"{key} is not a field: it follows {_DERIVED[key][0]}")
            node: Any = data
            for name in path[:-1]:
                node = node.get(name) if isinstance(node, dict) else None
            if not sep or len(path) < 2 or not isinstance(node, dict) or path[-1] not in node:
                raise InputError(
                    f"override must be part.field=value with a known field, got {item!r}"
                )
            if isinstance(node[path[-1]], dict):
                raise InputError(f"{key} is a group of fields: set one of {sorted(node[path[-1]])}")
            try:
                value = json.loads(raw)
            except json.JSONDecodeError:
                value = raw
            node[path[-1]] = value
        return self.from_dict(data)


# Sizes older configs stored in the parts: each now follows the named source, read so.
_DERIVED: dict[str, tuple[str, Callable[[FSFNetConfig], Any]]] = {
    "tokenizer.height": ("data.grid (its Z)", lambda cfg: cfg.data.grid[2]),
    "fusion.heights": ("data.grid (its Z)", lambda cfg: cfg.data.grid[2]),
    "predictor.history": ("data.history", lambda cfg: cfg.data.history),
    "predictor.future": ("data.future", lambda cfg: cfg.data.future),
    "predictor.num_codes": ("tokenizer.num_codes", lambda cfg: cfg.tokenizer.num_codes),
    "predictor.code_dim": ("tokenizer.code_dim", lambda cfg: cfg.tokenizer.code_dim),
    "planning.feature_dim": ("fusion.channels[0]", lambda cfg: cfg.fusion.channels[0]),
}
# The flat per-stage training fields of older configs -> their place now.
_OLD_TRAIN_KEYS: dict[str, str] = {
    f"train.{stage}_{old}": f"train.{stage}.{new}"
    for stage in STAGES
    for old, new in (("epochs", "epochs"), ("steps", "steps"), ("lr", "lr"))
} | {
    "train.fusion_val_steps": "train.fusion.val_steps",
    "train.fusion_table_lr_scale": "train.fusion.fast_lr_scale",
    "train.predictor_copy_lr_scale": "train.predictor.fast_lr_scale",
}


def _upgrade(data: Any) -> tuple[Any, dict[str, Any]]:
    """An older config dict in today's layout (a copy; anything else is left as it is) and
    the derived sizes it stored, which must agree with their sources."""
    if not isinstance(data, dict):
        return data, {}
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    derived: dict[str, Any] = {}
    for key in _DERIVED:
        part, name = key.split(".")
        if isinstance(data.get(part), dict) and name in data[part]:
            derived[key] = data[part].pop(name)
    train = data.get("train")
    if isinstance(train, dict):
        for old, new in _OLD_TRAIN_KEYS.items():
            name = old.split(".")[1]
            if name in train:
                stage, field_name = new.split(".")[1:]
                value = train.pop(name)
                schedule = train.setdefault(stage, {})
                if isinstance(schedule, dict):
                    if field_name in schedule:
                        raise InputError(f"config gives both {old} and {new}: keep {new}")
                    train[stage] = {**schedule, field_name: value}
    return data, derived


_PART_TYPES: dict[str, Any] = {
    "data": DataConfig,
    "tokenizer": TokenizerConfig,
    "predictor": PredictorConfig,
    "fusion": FusionConfig,
    "planning": PlanningConfig,
    "train": TrainConfig,
}


def _from_dict(cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, dict):
        raise InputError(f"{where} must be a mapping, got {type(data).__name__}")
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(known)
    if unknown:
        raise InputError(f"unknown keys in {where}: {sorted(unknown)}")
    values: dict[str, Any] = {}
    for name, value in data.items():
        default = _default_of(known[name])
        if dataclasses.is_dataclass(default):
            values[name] = _from_dict(type(default), value, f"{where}.{name}")
        else:
            values[name] = _checked(value, default, f"{where}.{name}")
    try:
        return cls(**values)
    except InputError as err:  # a stage's schedule learns its name here
        if _SOME_STAGE not in str(err):
            raise
        raise InputError(str(err).replace(_SOME_STAGE, where.removeprefix("config."))) from err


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
