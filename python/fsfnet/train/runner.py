"""``run_stages``: the three stages in order into one output folder, each starting from the
best checkpoint of the one before (``OUT/<stage>/best.pt``), with the folder guard that
keeps an earlier run from being trained over unless told to resume or overwrite.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from fsfnet.config import STAGES, FSFNetConfig
from fsfnet.errors import CheckpointError, InputError
from fsfnet.train.checkpoint import check_writable, load_checkpoint, load_weights, newest_intact
from fsfnet.train.distributed import DistContext
from fsfnet.train.stages import STAGE_TYPES
from fsfnet.train.trainer import FitResult, MetricsLog, Trainer


@dataclass
class StageRun:
    """What ``run_stages`` needs besides the config."""

    data: Path
    out: Path
    stages: tuple[str, ...] = STAGES
    # Where ``out/<stage>`` holds an earlier run: ``resume`` continues it, ``overwrite``
    # empties the stage folder and trains afresh; with neither, such a stage is an error.
    resume: bool = False
    overwrite: bool = False
    time_limits: dict[str, float] | None = None  # seconds per stage, setup included (demo)
    # The checkpoint the first of ``stages`` starts from, if not the best of the stage before
    # in ``out`` (the demo trains its no-vq fusion from the predictor of the main run).
    start: Path | None = None


def previous_checkpoint(out: Path, stage: str) -> Path | None:
    """The checkpoint a stage starts from: the best one of the stage before (None for the first)."""
    index = STAGES.index(stage)
    if index == 0:
        return None
    return out / STAGES[index - 1] / "best.pt"


def stage_files(folder: Path) -> list[Path]:
    """The checkpoints (and partial writes) a stage run leaves in its folder."""
    names = ("best.pt", "last.pt", "epoch-*.pt", "*.pt.tmp")
    return sorted({p for name in names for p in folder.glob(name) if p.is_file()})


def check_stage_folders(run: StageRun) -> None:
    """Refuse to train over an earlier run's checkpoints unless told to resume or overwrite."""
    if run.resume and run.overwrite:
        raise InputError("resume and overwrite exclude each other: pick one")
    if run.resume or run.overwrite:
        return
    found = earlier_run(run)
    if found:
        raise InputError(
            f"{found[0].parent} holds an earlier run: --resume continues it, "
            "--overwrite trains it afresh over it (or pick another --out)"
        )


def earlier_run(run: StageRun) -> list[Path]:
    """The checkpoints an earlier run left in the stage folders ``run`` would train into."""
    return [path for stage in run.stages for path in stage_files(run.out / stage)]


# The state-dict prefixes each stage trains.
STAGE_PARTS: dict[str, tuple[str, ...]] = {
    "tokenizer": ("vq.tokenizer.",),
    "predictor": ("vq.predictor.",),
    "fusion": ("fusion.", "planning."),
}


def _start_state(model: nn.Module, payload: dict[str, Any], stage: str) -> dict[str, Any]:
    """The checkpoint a stage starts from, for ``model``: the stages before must match it
    exactly; the parts this stage and later ones train keep the checkpoint's (untrained)
    weights where the shapes agree, else the model's own start (a later stage may be
    configured otherwise, e.g. a fusion with trust maps after a plain run)."""
    untrained = tuple(p for s in STAGES[STAGES.index(stage) :] for p in STAGE_PARTS[s])
    own = model.state_dict()
    state = {
        k: v
        for k, v in payload["model"].items()
        if not k.startswith(untrained) or (k in own and own[k].shape == v.shape)
    }
    state.update({k: v for k, v in own.items() if k.startswith(untrained) and k not in state})
    return {**payload, "model": state}


def _check_same_ego_motion(cfg: FSFNetConfig, payload: dict[str, Any], path: Path) -> None:
    """A stage starts from one trained on the same ego motion (``data.past_poses``): the
    predictor's inputs, the fusion's BEV flow and VQ-Mamba's alignment all follow it."""
    theirs = bool(payload.get("config", {}).get("data", {}).get("past_poses", False))
    if theirs != cfg.data.past_poses:
        raise CheckpointError(
            f"{path} was trained with data.past_poses={theirs}, this run has "
            f"{cfg.data.past_poses}: train every stage on one ego motion (--set "
            f"data.past_poses={str(theirs).lower()} to continue from it)"
        )


def run_stages(cfg: FSFNetConfig, run: StageRun, ctx: DistContext) -> dict[str, FitResult]:
    """Train the named stages in order into ``run.out``; return each stage's result."""
    from fsfnet.data.loader import WindowDataset, make_loader
    from fsfnet.data.occ3d import OccWindows

    check_stage_folders(run)
    torch.manual_seed(cfg.train.seed)
    h, f, grid = cfg.data.history, cfg.data.future, cfg.data.grid
    train_windows = OccWindows(run.data, "train", h, f, grid=grid)
    train_windows[0]  # reads one frame: a wrong grid fails here, before anything is written
    train_set = WindowDataset(train_windows)
    val_set = WindowDataset(OccWindows(run.data, "val", h, f, grid=grid))
    created = [p for p in (run.out / "config.json", run.out / "metrics.jsonl") if not p.exists()]
    if ctx.is_main:
        check_writable(run.out)
        cfg.save(run.out / "config.json")
    log = MetricsLog(run.out / "metrics.jsonl" if ctx.is_main else None)
    batch, workers = cfg.train.batch_size, cfg.train.workers
    train_loader = make_loader(
        train_set,
        batch,
        workers=workers,
        device=ctx.device,
        sampler=ctx.sampler(train_set, shuffle=True, seed=cfg.train.seed),
        drop_last=len(train_set) >= batch * ctx.world_size,
    )
    val_loader = make_loader(val_set, batch, workers=workers, device=ctx.device)

    results: dict[str, FitResult] = {}
    try:
        for stage_name in run.stages:
            began = time.perf_counter()
            trainer = _stage_trainer(cfg, run, stage_name, ctx, log)
            trainer.prepare(train_set)
            limit = (run.time_limits or {}).get(stage_name)
            if limit is not None:  # the stage's setup (its start state, its caches) counts too
                limit = max(1.0, limit - (time.perf_counter() - began))
            results[stage_name] = trainer.fit(train_loader, val_loader, time_limit_s=limit)
    except BaseException:
        # a run that failed before its first checkpoint leaves nothing behind
        if ctx.is_main and not any(stage_files(run.out / s) for s in STAGES):
            for path in created:
                path.unlink(missing_ok=True)
        raise
    return results


def _stage_trainer(
    cfg: FSFNetConfig, run: StageRun, stage_name: str, ctx: DistContext, log: MetricsLog
) -> Trainer:
    """The trainer of one stage: resumed from its newest intact checkpoint, or fresh (from the
    stage before's best checkpoint) in an emptied folder."""
    from fsfnet.models.fsfnet import FSFNet

    model = FSFNet(cfg).to(ctx.device)
    stage_dir = run.out / stage_name
    trainer_args = (model, cfg.to_dict(), cfg.train, ctx, stage_dir, log)
    found = newest_intact(stage_dir, stage_name) if run.resume else None
    if found is not None:
        resume_from, payload = found
        stage = STAGE_TYPES[stage_name](model, ctx.device)
        trainer = Trainer(stage, *trainer_args)
        trainer.resume(resume_from, payload)  # read once, by newest_intact
        log.drop(stage_name, after_step=trainer.step)  # the steps it trains again
        log.write(
            {"stage": stage_name, "event": "resume", "step": trainer.step, "from": str(resume_from)}
        )
        return trainer
    if run.resume and ctx.is_main:
        print(f"{stage_name}: nothing to resume (no intact checkpoint in {stage_dir}), training it")
    if ctx.is_main:  # a fresh run starts from an empty stage folder and log
        for old in stage_files(stage_dir):
            old.unlink()
        log.drop(stage_name)
    ctx.barrier()
    first = stage_name == run.stages[0] and run.start is not None
    start = run.start if first else previous_checkpoint(run.out, stage_name)
    if start is not None:
        if not start.exists():
            raise CheckpointError(
                f"stage {stage_name!r} starts from {start}, which does not exist: "
                f"train the {STAGES[STAGES.index(stage_name) - 1]!r} stage first"
            )
        payload = load_checkpoint(start)
        _check_same_ego_motion(cfg, payload, start)
        load_weights(model, _start_state(model, payload, stage_name), start)
    stage = STAGE_TYPES[stage_name](model, ctx.device)
    stage.begin()
    return Trainer(stage, *trainer_args)
