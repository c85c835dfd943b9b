"""The generic training loop shared by the three stages.

A :class:`Stage` says what is trained (``module``, whose ``forward(**inputs)`` returns
``(output, losses)``), how a loader batch becomes its inputs (moving to the device and
running the frozen parts), how it is validated, and, through hooks with defaults, what it
does at a fresh start, which parameters learn faster, how gradients are clipped and what
``best.pt`` keeps (:meth:`Stage.score`).
:class:`Trainer` does the rest: AdamW with a warm-up + cosine schedule, gradient clipping,
mixed precision on CUDA, DistributedDataParallel, a progress bar, the JSONL metrics log and
the checkpoints (``epoch-NNN.pt`` per validated epoch, the newest ``keep_epochs`` kept;
``best.pt`` by the stage's score, validation mIoU unless it says otherwise; ``last.pt``).
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import Dataset
from tqdm import tqdm

from fsfnet.config import StageSchedule, TrainConfig
from fsfnet.errors import CheckpointError, TrainingError
from fsfnet.train.checkpoint import load_checkpoint, load_weights, save_checkpoint
from fsfnet.train.distributed import DistContext, unwrap

CALIBRATION_STEPS = 3  # steps timed before a time-limited run starts planning its length
VALIDATION_SHARE = 0.15  # part of a time budget kept for validation and checkpoints
CLOSING_MARGIN = 1.5  # the time kept for the last validation: this x the longest one measured


class Stage:
    """One training stage, as the trainer sees it; a subclass sets ``name`` and ``module``
    and implements :meth:`inputs` and :meth:`validate`, the hooks have defaults."""

    name: str
    module: nn.Module  # the trained part; forward(**inputs) -> (output, {"loss": ...})
    # True: a fresh run validates and checkpoints its starting point, so best.pt is never
    # worse on validation than where the stage started.
    validate_at_start: bool = False

    def __init__(self, schedule: StageSchedule) -> None:
        self.fast_lr_scale = schedule.fast_lr_scale

    def inputs(self, batch: dict[str, Any]) -> dict[str, Any]:
        """The module's keyword inputs for a loader batch, on the device."""
        raise NotImplementedError

    def validate(self, module: nn.Module, batches: Iterable[dict[str, Any]]) -> dict[str, float]:
        """Validation metrics (``iou``, ``miou`` in percent, ``loss``, ...) over ``batches``."""
        raise NotImplementedError

    def begin(self) -> None:
        """Called once when a run of the stage starts afresh (not when it resumes)."""

    def prepare(self, windows: Dataset[dict[str, Any]]) -> dict[str, Any]:
        """Called before the stage's first step of every run, fresh or resumed, with the
        training windows: settings it derives from them, as dotted config keys and values
        (none by default)."""
        return {}

    def after_validation(self) -> None:
        """Called on every process after each validation (which runs on the main one only):
        where the stage changed weights while validating, it shares them here."""

    def resumed(self, metrics: dict[str, float]) -> None:
        """Called when a run resumes, with the validation metrics of the checkpoint it
        resumes from."""

    score_name = "miou"  # names the rule of :meth:`score` in checkpoints

    def score(self, metrics: dict[str, float]) -> float | None:
        """What ``best.pt`` keeps the highest of (validation mIoU, else minus the loss)."""
        return _score(metrics)

    def fast_parameters(self) -> list[nn.Parameter]:
        """Parameters that learn at ``fast_lr_scale`` x the stage's lr (none by default)."""
        return []

    def param_groups(self, lr: float) -> list[dict[str, Any]]:
        """The optimizer's groups: :meth:`fast_parameters` at ``fast_lr_scale * lr`` (when
        there are any), every other trained parameter at ``lr``."""
        fast = [p for p in self.fast_parameters() if p.requires_grad]
        ids = {id(p) for p in fast}
        rest = [p for p in self.module.parameters() if p.requires_grad and id(p) not in ids]
        if not fast:
            return [{"params": rest}]
        return [{"params": fast, "lr": lr * self.fast_lr_scale}, {"params": rest, "lr": lr}]

    def clip_sets(self) -> list[list[nn.Parameter]]:
        """Sets of parameters whose gradient norms are clipped each on its own (one set, all
        trained parameters, by default)."""
        return [[p for p in self.module.parameters() if p.requires_grad]]


class MetricsLog:
    """Appends one JSON object per line; ``None`` path (other ranks) writes nothing."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)

    def write(self, record: dict[str, Any]) -> None:
        if self.path is None:
            return
        with self.path.open("a") as f:
            f.write(json.dumps({"time": round(time.time(), 3), **record}) + "\n")

    def drop(self, stage: str, after_step: int = -1) -> int:
        """Delete the lines of ``stage`` past ``after_step`` (all of them by default): a stage
        resumed from step s repeats the steps after s, a stage trained afresh all of its own.
        Returns how many lines went."""
        if self.path is None or not self.path.is_file():
            return 0
        kept, dropped = [], 0
        for line in self.path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:  # a line cut short by a crash
                dropped += 1
                continue
            past = int(record.get("step", 0)) > after_step
            stale = "event" not in record or after_step < 0  # events of a replaced run go
            if record.get("stage") == stage and past and stale:
                dropped += 1
            else:
                kept.append(line)
        if dropped:
            tmp = self.path.with_name(self.path.name + ".tmp")
            tmp.write_text("".join(line + "\n" for line in kept))
            tmp.replace(self.path)
        return dropped


@dataclass
class _Plan:
    """Optimizer steps the schedule spans; a time-limited run may shorten it."""

    total: int
    warmup: int
    schedule: str
    min_ratio: float

    def factor(self, step: int) -> float:
        warmup = min(self.warmup, self.total // 10)  # a short stage keeps most steps at peak
        if warmup > 0 and step < warmup:
            return (step + 1) / warmup
        if self.schedule == "constant":
            return 1.0
        span = max(1, self.total - warmup)
        progress = min(1.0, (step - warmup) / span)
        return self.min_ratio + (1 - self.min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


@dataclass
class FitResult:
    """What a stage run produced."""

    best: Path | None
    last: Path | None
    step: int
    epoch: int
    metrics: dict[str, float] = field(default_factory=dict)
    model: nn.Module | None = None  # the trained model (the whole FSFNet), in memory


class Trainer:
    """Trains ``stage.module`` and checkpoints ``model`` (the whole FSFNet) into ``out_dir``."""

    def __init__(
        self,
        stage: Stage,
        model: nn.Module,
        config: dict[str, Any],
        train_cfg: TrainConfig,
        ctx: DistContext,
        out_dir: Path,
        log: MetricsLog,
    ) -> None:
        self.stage = stage
        self.model = model
        self.config = config
        self.cfg = train_cfg
        self.ctx = ctx
        self.out_dir = out_dir
        self.log = log
        schedule = train_cfg.stage(stage.name)
        self.epochs = schedule.epochs
        self.max_steps = schedule.steps
        self.val_steps = schedule.val_steps  # validation inside an epoch too (best.pt only)
        self.closing_s = 0.0  # the longest validation + checkpoint of this run, in seconds
        self.keep_margin = schedule.keep_margin
        self.module = ctx.wrap(stage.module)
        lr = schedule.lr
        params = stage.param_groups(lr)
        self.optimizer = adamw(decay_groups(params, train_cfg.weight_decay), lr)
        # Each set of parameters has its gradient norm clipped on its own: a stage that trains
        # two heads on a summed loss (the fusion and the planning head) must not let the
        # larger gradient scale the other's steps down.
        self._clip_sets = stage.clip_sets()
        self.plan = _Plan(1, train_cfg.warmup_steps, train_cfg.schedule, train_cfg.min_lr_ratio)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, self.plan.factor)
        use_amp = train_cfg.amp and ctx.device.type == "cuda"
        bf16 = use_amp and torch.cuda.is_bf16_supported()
        self.amp_dtype = torch.bfloat16 if bf16 else torch.float16
        self.use_amp = use_amp
        self.scaler = torch.amp.GradScaler("cuda", enabled=use_amp and not bf16)
        self.step = 0
        self.epoch = 0
        self.best_score: float | None = None

    # -- public ---------------------------------------------------------------------------

    def prepare(self, windows: Dataset[dict[str, Any]]) -> None:
        """The stage's look at the training windows (:meth:`Stage.prepare`): what it derives
        is logged and written into the config its checkpoints carry."""
        derived = self.stage.prepare(windows)
        for key, value in derived.items():
            *parents, leaf = key.split(".")
            section = self.config
            for name in parents:
                section = section[name]
            section[leaf] = value
        if derived:
            self.log.write(
                {"stage": self.stage.name, "event": "derived", "step": self.step, **derived}
            )

    def resume(self, path: Path, payload: dict[str, Any] | None = None) -> None:
        """Continue from a checkpoint of this stage: weights, optimizer, schedule, counters
        (``payload``: the checkpoint already read from ``path``)."""
        payload = load_checkpoint(path) if payload is None else payload
        if payload["stage"] != self.stage.name:
            raise CheckpointError(
                f"cannot resume stage {self.stage.name!r} from {path} (stage {payload['stage']!r})"
            )
        load_weights(self.model, payload, path)
        if payload["optimizer"] is not None:
            try:
                self.optimizer.load_state_dict(payload["optimizer"])
            except ValueError as error:  # parameter groups of another model or version
                raise CheckpointError(
                    f"cannot resume the optimizer from {path}: {error}; train the stage "
                    "afresh (without --resume)"
                ) from error
        if payload["scheduler"] is not None:
            self.scheduler.load_state_dict(payload["scheduler"])
        self.step = int(payload["step"])
        self.epoch = int(payload["epoch"])
        extra = payload.get("extra", {})
        # a best score measured by another rule (a run begun by an older release) cannot be
        # compared: the next validation sets best.pt afresh
        same_rule = extra.get("score_name", Stage.score_name) == self.stage.score_name
        self.best_score = extra.get("best_score") if same_rule else None
        if "torch_rng" in extra:  # random voxel subsets, code restarts: continue the same stream
            torch.set_rng_state(extra["torch_rng"])
        self.stage.resumed(payload.get("metrics") or {})

    def fit(
        self,
        train_loader: Any,
        val_loader: Any | None,
        *,
        time_limit_s: float | None = None,
    ) -> FitResult:
        """Train until the stage's epochs (or steps, or time) are spent; return the checkpoints."""
        per_epoch = max(1, len(train_loader))
        total = self.epochs * per_epoch
        configured = min(total, self.max_steps) if self.max_steps else total
        self.plan.total = configured
        started = time.perf_counter()
        metrics: dict[str, float] = {}
        existing = self.out_dir / "last.pt"
        last: Path | None = existing if self._done() and existing.exists() else None
        bar = tqdm(
            total=self.plan.total,
            initial=self.step,
            desc=self.stage.name,
            unit="step",
            disable=None if self.ctx.is_main else True,
            dynamic_ncols=True,
        )
        if self.step == 0 and self.stage.validate_at_start:
            # the untrained state is a candidate for best.pt (the fusion starts at BEV flow:
            # training must beat it on validation, or the stage hands on its starting point)
            _, last = self._validate_and_keep(val_loader)
        done_at: list[float] = []  # when each step of this run ended
        while not self._done():
            sampler = getattr(train_loader, "sampler", None)
            if sampler is not None and hasattr(sampler, "set_epoch"):
                sampler.set_epoch(self.epoch)
            for batch in train_loader:
                tick = time.perf_counter()
                losses, samples = self._train_step(batch)
                done_at.append(time.perf_counter())
                seconds = done_at[-1] - tick
                rate = samples * self.ctx.world_size / max(seconds, 1e-9)
                bar.update(1)
                bar.set_postfix(loss=f"{losses['loss']:.4f}", samples_s=f"{rate:.2f}")
                if self.step % self.cfg.log_every == 0 or self.step == self.plan.total:
                    self._log_train(losses, rate)
                if time_limit_s is not None and len(done_at) > CALIBRATION_STEPS:
                    self._plan_for_time(done_at, time_limit_s, started, configured)
                    bar.total = self.plan.total
                if self.val_steps and self.step % self.val_steps == 0 and not self._done():
                    self._validate_and_keep(val_loader, epoch_end=False)
                if self._done() or self._out_of_time(time_limit_s, started):
                    break
            self.epoch += 1
            out_of_time = self._out_of_time(time_limit_s, started)
            if out_of_time:
                self.plan.total = self.step  # what was reached is the whole run
            if self.epoch % self.cfg.val_every == 0 or self._done():
                metrics, last = self._validate_and_keep(val_loader)
        bar.close()
        if last is None:  # nothing to train (0 epochs): still hand the next stage a checkpoint
            _, last = self._validate_and_keep(val_loader)
        best = self.out_dir / "best.pt"
        return FitResult(
            best=best if self.ctx.is_main else None,
            last=last if self.ctx.is_main else None,
            step=self.step,
            epoch=self.epoch,
            metrics=metrics,
            model=self.model,
        )

    # -- one step -------------------------------------------------------------------------

    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
        if not self.use_amp:
            return contextlib.nullcontext()
        return torch.autocast(device_type="cuda", dtype=self.amp_dtype)

    def _train_step(self, batch: dict[str, Any]) -> tuple[dict[str, float], int]:
        self.module.train()
        inputs = self.stage.inputs(batch)
        samples = _batch_size(batch)
        with self._autocast():
            _, losses = self.module(**inputs)
        loss = losses["loss"]
        if not torch.isfinite(loss.detach()):
            raise TrainingError(
                f"{self.stage.name} loss is {loss.item()} at step {self.step}; "
                f"lower train.{self.stage.name}.lr or enable train.grad_clip"
            )
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        if self.cfg.grad_clip > 0:
            self.scaler.unscale_(self.optimizer)
            self._clip_gradients()
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        self.step += 1
        return {k: float(v.detach()) for k, v in losses.items() if v.numel() == 1}, samples

    def _clip_gradients(self) -> None:
        for params in self._clip_sets:
            torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)

    # -- bookkeeping ----------------------------------------------------------------------

    def _drop_old_epochs(self) -> None:
        """Delete all but the newest ``keep_epochs`` epoch checkpoints (0 keeps them all)."""
        keep = self.cfg.keep_epochs
        if keep > 0:
            numbered = [p for p in self.out_dir.glob("epoch-*.pt") if p.stem[6:].isdigit()]
            for old in sorted(numbered, key=lambda p: int(p.stem[6:]))[:-keep]:
                old.unlink()

    def _done(self) -> bool:
        return self.step >= self.plan.total

    @staticmethod
    def _out_of_time(limit: float | None, started: float) -> bool:
        return limit is not None and time.perf_counter() - started >= limit

    def _plan_for_time(
        self, done_at: list[float], limit: float, started: float, configured: int
    ) -> None:
        """Shorten the schedule to the steps the rest of the time budget affords, less the time
        kept for the last validation (:func:`closing_reserve`).

        The pace is measured from the end of the first step (which pays for warm-up) to now,
        loading, logging and the validations within the run included, and re-measured at
        every step.
        """
        per_step = (done_at[-1] - done_at[0]) / (len(done_at) - 1)
        remaining = limit - closing_reserve(limit, self.closing_s) - (done_at[-1] - started)
        affordable = self.step + max(0, int(remaining / max(per_step, 1e-9)))
        self.plan.total = max(self.step, min(configured, affordable))

    def _validate_and_keep(
        self, val_loader: Any | None, epoch_end: bool = True
    ) -> tuple[dict[str, float], Path]:
        """Validate, then checkpoint (:meth:`_checkpoint`); times the two for the planner."""
        tick = time.perf_counter()
        metrics = self._validate(val_loader)
        last = self._checkpoint(metrics, epoch_end=epoch_end)
        self.closing_s = max(self.closing_s, time.perf_counter() - tick)
        return metrics, last

    def _log_train(self, losses: dict[str, float], rate: float) -> None:
        self.log.write(
            {
                "stage": self.stage.name,
                "split": "train",
                "step": self.step,
                "epoch": self.epoch + 1,  # 1-based, as in the validation lines
                "lr": self.optimizer.param_groups[0]["lr"],
                "samples_per_s": round(rate, 3),
                **losses,
            }
        )

    def _validate(self, val_loader: Any | None) -> dict[str, float]:
        metrics: dict[str, float] = {}
        if val_loader is not None and self.ctx.is_main:
            module = unwrap(self.module)
            module.eval()
            with torch.no_grad(), self._autocast():
                metrics = self.stage.validate(module, _limit(val_loader, self.cfg.val_batches))
            self.log.write(
                {
                    "stage": self.stage.name,
                    "split": "val",
                    "step": self.step,
                    "epoch": self.epoch,
                    **metrics,
                }
            )
        self.ctx.barrier()
        self.stage.after_validation()
        return metrics

    def _checkpoint(self, metrics: dict[str, float], epoch_end: bool = True) -> Path:
        """Save ``epoch-NNN.pt`` and ``last.pt`` (at an epoch's end: what ``--resume`` continues
        from) and ``best.pt`` when the validation score improved."""
        last = self.out_dir / "last.pt"
        if self.ctx.is_main:
            score = self.stage.score(metrics)
            improved = self.best_score is None or (
                score is not None and score > self.best_score + self.keep_margin
            )
            if improved and score is not None:
                self.best_score = score
            state: dict[str, Any] = {
                "model": self.model,
                "config": self.config,
                "stage": self.stage.name,
                "step": self.step,
                "epoch": self.epoch,
                "optimizer": self.optimizer,
                "scheduler": self.scheduler,
                "metrics": metrics,
                "extra": {
                    "total_steps": self.plan.total,
                    "best_score": self.best_score,
                    "score_name": self.stage.score_name,
                    "torch_rng": torch.get_rng_state(),
                },
            }
            if epoch_end:
                save_checkpoint(self.out_dir / f"epoch-{self.epoch:03d}.pt", **state)
                save_checkpoint(last, **state)
                self._drop_old_epochs()
            if improved or not (self.out_dir / "best.pt").exists():
                save_checkpoint(self.out_dir / "best.pt", **state)
        self.ctx.barrier()
        return last


def closing_reserve(limit_s: float, closing_s: float) -> float:
    """Seconds of a stage's time budget ``limit_s`` kept for its last validation and
    checkpoint: ``CLOSING_MARGIN`` x the longest validation + checkpoint measured so far
    (``closing_s``), at most ``VALIDATION_SHARE`` of the budget, and that share until one has
    been measured. (A fixed share left about a tenth of the demo's tokenizer stage unused: its
    validation takes 4-5 s of its 214.)"""
    share = limit_s * VALIDATION_SHARE
    return share if closing_s <= 0 else min(share, CLOSING_MARGIN * closing_s)


def adamw(groups: list[dict[str, Any]], lr: float) -> torch.optim.AdamW:
    """AdamW on ``groups``, by torch's fused kernel where it has one for the parameters (CPU and
    CUDA float tensors, torch >= 2.4: one pass over all of them, where the default runs a few
    small operations per parameter tensor; on the demo's CPU steps 2-4 ms against 12-23 ms),
    else by the default implementation. Both compute the same update."""
    try:
        return torch.optim.AdamW(groups, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):  # an older torch, or unsupported parameters
        return torch.optim.AdamW(groups, lr=lr)


def decay_groups(groups: list[dict[str, Any]], weight_decay: float) -> list[dict[str, Any]]:
    """``groups`` split for AdamW so that only weight matrices and kernels decay: biases, norm
    scales (1-D) and parameters flagged ``_no_weight_decay`` (Mamba's ``A_log``, ``D``, dt bias,
    whose decay would pull every state towards no memory) keep ``weight_decay`` 0."""
    out = []
    for group in groups:
        params = list(group["params"])
        keep = [p for p in params if p.ndim < 2 or getattr(p, "_no_weight_decay", False)]
        kept = {id(p) for p in keep}
        decay = [p for p in params if id(p) not in kept]
        for chosen, rate in ((decay, weight_decay), (keep, 0.0)):
            if chosen:
                out.append({**group, "params": chosen, "weight_decay": rate})
    return out


def _score(metrics: dict[str, float]) -> float | None:
    """Higher is better: validation mIoU, else minus the validation loss."""
    if "miou" in metrics:
        return float(metrics["miou"])
    if "loss" in metrics:
        return -float(metrics["loss"])
    return None


def _limit(loader: Iterable[Any], batches: int) -> Iterator[Any]:
    for i, batch in enumerate(loader):
        if batches and i >= batches:
            return
        yield batch


def _batch_size(batch: dict[str, Any]) -> int:
    history = batch.get("history")
    return int(history.shape[0]) if history is not None else 1
