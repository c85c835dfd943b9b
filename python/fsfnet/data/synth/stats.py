"""How close a dataset is to real Occ3D: class distribution and Copy-Paste difficulty.

A plain NumPy yardstick for the synthetic world (the published metrics live in
``fsfnet.metrics``).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from fsfnet.labels import (
    CLASS_NAMES,
    FREE,
    NUM_SEMANTIC,
    OCC3D_FREE_FRACTION,
    OCC3D_OCCUPIED_PERCENT,
)

# Share of each class among the occupied voxels of real Occ3D-nuScenes, percent.
REAL_OCCUPIED_PERCENT: dict[str, float] = dict(
    zip(CLASS_NAMES[:NUM_SEMANTIC], OCC3D_OCCUPIED_PERCENT, strict=True)
)
REAL_FREE_FRACTION = OCC3D_FREE_FRACTION


def real_distribution() -> np.ndarray:
    """(17,) the real occupied-class distribution, normalised to sum 1."""
    values = np.array([REAL_OCCUPIED_PERCENT[name] for name in CLASS_NAMES[:NUM_SEMANTIC]])
    return values / values.sum()


def label_counts(frames: Iterable[np.ndarray]) -> np.ndarray:
    """(18,) voxel counts of every label over some frames."""
    counts = np.zeros(FREE + 1, np.int64)
    for frame in frames:
        counts += np.bincount(np.asarray(frame).reshape(-1), minlength=FREE + 1)[: FREE + 1]
    return counts


def tv_distance(counts: np.ndarray) -> float:
    """Total-variation distance between the occupied-class distribution and real Occ3D's."""
    occupied = counts[:NUM_SEMANTIC].astype(np.float64)
    if occupied.sum() == 0:
        return 1.0
    return float(0.5 * np.abs(occupied / occupied.sum() - real_distribution()).sum())


# The metric protocol of the Copy-Paste yardstick (fsfnet.metrics): all voxels count and a
# class absent from the targets scores 1, so the mIoU is defined on every split.
COPY_PASTE_PROTOCOL = "occworld"


def copy_last_scores(pairs: Iterable[tuple[np.ndarray, np.ndarray]]) -> tuple[float, float]:
    """(IoU, mIoU) in percent of predicting ``target`` with ``last`` over all pairs.

    Scored with :class:`fsfnet.metrics.OccupancyMetrics` under :data:`COPY_PASTE_PROTOCOL`;
    counts are summed over the pairs. NaN for both when there is no pair.
    """
    from fsfnet.metrics import OccupancyMetrics

    metrics = OccupancyMetrics(horizons=1, protocol=COPY_PASTE_PROTOCOL)
    for last, target in pairs:
        # (1, 1, V, 1, 1): one sample, one horizon, every voxel a column of its own
        metrics.update(
            np.asarray(last).reshape(1, 1, -1, 1, 1), np.asarray(target).reshape(1, 1, -1, 1, 1)
        )
    if metrics.samples == 0:
        return float("nan"), float("nan")
    scores = metrics.compute().horizons[0]
    return float(scores.iou), float(scores.miou)
