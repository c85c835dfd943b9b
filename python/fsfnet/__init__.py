"""fsfnet: 4D occupancy forecasting with FSF-Net.

``from fsfnet import bevflow`` gives the Rust BEV-flow engine; the learned model lives
in :mod:`fsfnet.models`, training in :mod:`fsfnet.train`, evaluation in
:mod:`fsfnet.evaluate`.
"""

from __future__ import annotations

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
    "FsfnetError",
    "InputError",
    "__version__",
    "bevflow",
]
