"""Training checkpoints: one ``torch.save`` file holding weights, config and loop state.

The layout is the one of docs/internals.md ("Checkpoints"), so ``FSFNet.load`` reads the
weights of any training checkpoint::

    {"format": "fsfnet-checkpoint", "version": 1, "config": FSFNetConfig.to_dict(),
     "stage": str, "step": int, "epoch": int, "model": state_dict,
     "optimizer": state_dict | None, "scheduler": state_dict | None, "metrics": {...}}
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from fsfnet.errors import CheckpointError

FORMAT = "fsfnet-checkpoint"
VERSION = 1
REQUIRED = ("config", "stage", "step", "epoch", "model")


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
    """Write a checkpoint atomically (a temporary file renamed into place) and return its path.

    ``extra`` holds loop state beyond the standard keys (e.g. the planned step count).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": config,
        "stage": stage,
        "step": int(step),
        "epoch": int(epoch),
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "metrics": dict(metrics or {}),
        "extra": dict(extra or {}),
    }
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as handle:
            torch.save(payload, handle)
            handle.flush()
            os.fsync(handle.fileno())  # on disk before the rename makes it the checkpoint
        os.replace(tmp, path)
    except (OSError, RuntimeError) as err:  # torch reports a full disk as a RuntimeError
        tmp.unlink(missing_ok=True)
        reason = err.strerror if isinstance(err, OSError) and err.strerror else err
        raise CheckpointError(f"cannot write checkpoint {path}: {reason}") from err
    return path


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


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (on the CPU) and check its layout."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a folder, not a checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a damaged file
        raise CheckpointError(
            f"cannot read checkpoint {path}: not a torch checkpoint ({type(err).__name__})"
        ) from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an fsfnet checkpoint")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{path} has version {payload.get('version')}, expected {VERSION}")
    missing = [key for key in REQUIRED if key not in payload]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks {missing}")
    return payload


def load_weights(model: torch.nn.Module, payload: dict[str, Any], path: str | Path) -> None:
    """Load ``payload["model"]`` into ``model`` strictly; a mismatch or a NaN / inf weight
    names the checkpoint."""
    from fsfnet.models.fsfnet import check_finite

    check_finite(payload["model"], f"checkpoint {path}")
    try:
        model.load_state_dict(payload["model"], strict=True)
    except RuntimeError as err:
        raise CheckpointError(f"checkpoint {path} does not match the model: {err}") from err
