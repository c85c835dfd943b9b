"""Training configuration: one dataclass for the three stages, with the two presets.

The paper keeps "the learning rate and optimizer ... of previous work" (OccWorld): AdamW,
lr 1e-3, weight decay 0.01, a warm-up then cosine decay, gradient clipping, batch size 1.
"""

from __future__ import annotations

from dataclasses import dataclass

from fsfnet.errors import InputError

STAGES = ("tokenizer", "predictor", "fusion")
MAX_COUNT = 10**9  # epochs or steps beyond any run (larger ones overflow the schedule)
SCHEDULES = ("cosine", "constant")


@dataclass
class TrainConfig:
    # Length of each stage. A stage stops after its epochs, or earlier after its steps
    # (optimizer steps; 0 = no step limit).
    tokenizer_epochs: int = 200  # OccWorld trains its VQ-VAE for 200 epochs
    predictor_epochs: int = 200  # OccWorld trains its world model for 200 epochs
    fusion_epochs: int = 24  # ours: the fusion starts from two good coarse forecasts
    tokenizer_steps: int = 0
    predictor_steps: int = 0
    fusion_steps: int = 0
    batch_size: int = 1  # per process; the paper trains with batch size 1
    # Peak learning rate of AdamW per stage (OccWorld: 1e-3).
    tokenizer_lr: float = 1e-3
    predictor_lr: float = 1e-3
    fusion_lr: float = 1e-3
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
    val_every: int = 1  # validate (and keep a checkpoint) every N epochs
    # epoch-NNN.pt files kept per stage, the newest (0: every one); best.pt and last.pt stay.
    # A paper-preset checkpoint is tens of MB and a stage has up to 200 epochs.
    keep_epochs: int = 5
    # The fusion stage also validates every N optimizer steps inside an epoch, updating
    # best.pt only (0: off): the demo's time-limited fusion is shorter than an epoch.
    fusion_val_steps: int = 0
    # The fusion's gate, class-weight and skip-scale tables (a few thousand values read per
    # voxel) learn at this multiple of fusion_lr: a gate logit must travel several units to
    # switch sources, which Adam's ~lr-sized steps would take thousands of steps to do.
    fusion_table_lr_scale: float = 1.0
    # The predictor's copy bonus (one logit per future frame, starting at
    # predictor.copy_prior, several nats) learns at this multiple of predictor_lr, so that a
    # short run can lower it where the last codes are wrong (at 1x it moves ~0.3 nat in 150
    # steps and the predictor stays a copy of its input).
    predictor_copy_lr_scale: float = 1.0
    val_batches: int = 0  # validation batches per run; 0 = the whole split
    log_every: int = 10  # optimizer steps between lines of the metrics log
    seed: int = 0

    @classmethod
    def paper(cls) -> TrainConfig:
        return cls()

    @classmethod
    def tiny(cls) -> TrainConfig:
        return cls(
            tokenizer_epochs=8,
            predictor_epochs=8,
            fusion_epochs=4,
            batch_size=2,
            # small models on few samples tolerate (and need) a larger step
            tokenizer_lr=2e-3,
            predictor_lr=2e-3,
            fusion_lr=3e-3,
            fusion_table_lr_scale=10.0,
            predictor_copy_lr_scale=30.0,
            warmup_steps=20,
            workers=0,  # loading a small grid is cheaper than a worker process on 2 cores
            val_batches=8,
            log_every=5,
        )

    def epochs(self, stage: str) -> int:
        """Epochs of ``stage`` (one of :data:`STAGES`)."""
        return int(getattr(self, f"{stage}_epochs"))

    def lr(self, stage: str) -> float:
        """Peak learning rate of ``stage``."""
        return float(getattr(self, f"{stage}_lr"))

    def steps(self, stage: str) -> int:
        """Step limit of ``stage``; 0 means none."""
        return int(getattr(self, f"{stage}_steps"))

    def check(self) -> None:
        """Raise :class:`InputError` naming the first field with an impossible value."""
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
            "fusion_val_steps",
            "fusion_table_lr_scale",
            "predictor_copy_lr_scale",
        ):
            if getattr(self, name) < 0:
                raise InputError(f"train.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 <= self.seed < 2**63:
            raise InputError(f"train.seed must be in [0, 2**63), got {self.seed!r}")
        for stage in STAGES:
            if self.epochs(stage) < 0 or self.steps(stage) < 0:
                raise InputError(f"train.{stage}_epochs and train.{stage}_steps must be >= 0")
            if self.epochs(stage) > MAX_COUNT or self.steps(stage) > MAX_COUNT:
                raise InputError(
                    f"train.{stage}_epochs and train.{stage}_steps must be <= {MAX_COUNT}"
                )
            if not self.lr(stage) > 0:
                raise InputError(f"train.{stage}_lr must be > 0, got {self.lr(stage)!r}")
        if self.schedule not in SCHEDULES:
            raise InputError(f"train.schedule must be one of {SCHEDULES}, got {self.schedule!r}")
