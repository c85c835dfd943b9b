"""The checkpoint file: one ``torch.save`` dict holding the weights, the config and the state
of the training loop (docs/contracts.md, "Checkpoints")::

    {"format": "fsfnet-checkpoint", "version": 1, "config": FSFNetConfig.to_dict(),
     "stage": str, "step": int, "epoch": int, "model": state_dict,
     "optimizer": state_dict | None, "scheduler": state_dict | None, "metrics": {...},
     "extra": {...}}

This module is the one place that knows the layout: ``FSFNet.save`` / ``FSFNet.load``, the
trainer and ``fsfnet eval`` all read and write through it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from fsfnet.errors import CheckpointError

FORMAT = "fsfnet-checkpoint"
VERSION = 1
REQUIRED = ("config", "stage", "step", "epoch", "model")


def make(
    model: nn.Module,
    config: dict[str, Any],
    *,
    stage: str,
    step: int = 0,
    epoch: int = 0,
    optimizer: dict[str, Any] | None = None,
    scheduler: dict[str, Any] | None = None,
    metrics: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The checkpoint dict of ``model`` (weights copied to the CPU); ``optimizer`` and
    ``scheduler`` are state dicts, ``extra`` loop state beyond the standard keys."""
    return {
        "format": FORMAT,
        "version": VERSION,
        "config": config,
        "stage": stage,
        "step": int(step),
        "epoch": int(epoch),
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": optimizer,
        "scheduler": scheduler,
        "metrics": dict(metrics or {}),
        "extra": dict(extra or {}),
    }


def write(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` atomically (a temporary file renamed into place): a crash or a full
    disk leaves the previous file whole. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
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


def read(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint file (on the CPU, weights only) and check its layout."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a folder, not a checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"checkpoint file {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a damaged file
        raise CheckpointError(
            f"cannot read checkpoint {path}: not a torch checkpoint ({type(err).__name__})"
        ) from err
    try:
        check_layout(payload)
    except CheckpointError as err:
        raise CheckpointError(f"{path}: {err}") from err
    return payload


def check_layout(payload: Any) -> None:
    """Raise :class:`CheckpointError` unless ``payload`` is a checkpoint dict of this version."""
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"not an fsfnet checkpoint (no format {FORMAT!r})")
    if payload.get("version") != VERSION:
        raise CheckpointError(
            f"checkpoint version {payload.get('version')!r} is not supported "
            f"(this fsfnet reads version {VERSION})"
        )
    missing = [key for key in REQUIRED if key not in payload]
    if missing:
        raise CheckpointError(f"the checkpoint lacks {missing}")
    if not isinstance(payload["model"], dict):
        raise CheckpointError(
            f"the checkpoint's model is not a state dict ({type(payload['model']).__name__})"
        )


def load_weights(model: nn.Module, payload: dict[str, Any], where: str | Path = "") -> None:
    """Load ``payload["model"]`` into ``model`` strictly; a NaN / inf weight or a mismatch
    names the checkpoint (``where``, its path, when given)."""
    name = f"checkpoint {where}" if str(where) else "checkpoint"
    check_finite(payload["model"], name)
    try:
        model.load_state_dict(payload["model"], strict=True)
    except (RuntimeError, TypeError, AttributeError) as err:
        raise CheckpointError(f"{name} weights do not match the model: {err}") from err


def check_finite(state: dict[str, Any], what: str) -> None:
    """Raise :class:`CheckpointError` naming the floating-point tensors of a state dict
    that hold NaN or inf (``what`` names the checkpoint in the message)."""
    bad = [
        name
        for name, value in state.items()
        if isinstance(value, Tensor)
        and value.is_floating_point()
        and not bool(torch.isfinite(value).all())
    ]
    if bad:
        raise CheckpointError(
            f"{what} holds NaN or inf weights ({', '.join(bad[:3])}"
            f"{' ...' if len(bad) > 3 else ''}): it is damaged or came from a diverged run"
        )
