"""fsfnet: 4D occupancy forecasting with FSF-Net.

``from fsfnet import bevflow`` gives the Rust BEV-flow engine; the learned model lives
in :mod:`fsfnet.models`, training in :mod:`fsfnet.train`, evaluation in
:mod:`fsfnet.evaluate`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from fsfnet import bevflow
from fsfnet.errors import CheckpointError, DataError, FsfnetError, InputError
from fsfnet.labels import CLASS_NAMES, FREE, NUM_LABELS

__version__ = "0.1.0"

__all__ = [
    "CLASS_NAMES",
    "FREE",
    "NUM_LABELS",
    "CheckpointError",
    "DataError",
    "FSFNet",
    "FsfnetError",
    "InputError",
    "__version__",
    "bevflow",
]

if TYPE_CHECKING:
    from fsfnet.models.fsfnet import FSFNet


def __getattr__(name: str) -> Any:
    # The model pulls in torch; load it on first use so `import fsfnet` stays light.
    if name == "FSFNet":
        from fsfnet.models.fsfnet import FSFNet

        return FSFNet
    raise AttributeError(f"module 'fsfnet' has no attribute {name!r}")
