"""The trainer's checkpoints: written with the optimizer, schedule and loop state, found
again by ``--resume``. The file layout is :mod:`fsfnet.models.checkpoint`'s, so
``FSFNet.load`` reads the weights of any of them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from fsfnet.errors import CheckpointError
from fsfnet.models import checkpoint as checkpoint_file
from fsfnet.models.checkpoint import load_weights as load_weights
from fsfnet.models.checkpoint import read as load_checkpoint


def save_checkpoint(
    path: str | Path,
    *,
    model: torch.nn.Module,
    config: dict[str, Any],
    stage: str,
    step: int,
    epoch: int,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any = None,
    metrics: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint atomically and return its path; ``extra`` holds loop state beyond
    the standard keys (e.g. the planned step count)."""
    payload = checkpoint_file.make(
        model,
        config,
        stage=stage,
        step=step,
        epoch=epoch,
        optimizer=optimizer.state_dict() if optimizer is not None else None,
        scheduler=scheduler.state_dict() if scheduler is not None else None,
        metrics=metrics,
        extra=extra,
    )
    return checkpoint_file.write(path, payload)


def check_writable(folder: Path) -> None:
    """Fail at once, not after an epoch of work, when ``folder`` cannot take files."""
    probe = folder / ".fsfnet-write-test"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"fsfnet")
        probe.unlink()
    except OSError as err:
        raise CheckpointError(f"cannot write into {folder}: {err.strerror or err}") from err


def newest_intact(folder: Path, stage: str) -> tuple[Path, dict[str, Any]] | None:
    """The checkpoint of ``stage`` in ``folder`` that ``--resume`` continues from: the one at
    the highest step among ``last.pt`` and ``epoch-NNN.pt`` that can be read (a file damaged
    by a crash or a full disk is skipped), with its payload; None when there is none."""
    found: tuple[Path, dict[str, Any]] | None = None
    for path in [folder / "last.pt", *sorted(folder.glob("epoch-*.pt"))]:
        if not path.is_file():
            continue
        try:
            payload = load_checkpoint(path)
        except CheckpointError:
            continue
        if payload["stage"] == stage and (found is None or payload["step"] > found[1]["step"]):
            found = (path, payload)
    return found
