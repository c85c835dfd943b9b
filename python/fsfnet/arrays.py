"""Host arrays of array-likes: one conversion for every public entry point."""

from __future__ import annotations

from typing import Any


def host(value: Any) -> Any:
    """A torch tensor (on any device, detached) as a numpy array; anything else as it is.

    Does not import torch, so the BEV-flow wrapper stays light.
    """
    if type(value).__module__.startswith("torch"):
        return value.detach().cpu().numpy()
    return value
