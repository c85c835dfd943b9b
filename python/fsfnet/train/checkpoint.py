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
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (on the CPU) and check its layout."""
    path = Path(path)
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
    """Load ``payload["model"]`` into ``model`` strictly; a mismatch names the checkpoint."""
    try:
        model.load_state_dict(payload["model"], strict=True)
    except RuntimeError as err:
        raise CheckpointError(f"checkpoint {path} does not match the model: {err}") from err
