"""Occupancy forecasting metrics: IoU, mIoU, per-class and BEV IoU per future horizon.

Counts (true positives, predicted positives, ground-truth positives) are summed over the
whole split per horizon and only then turned into IoU = TP / (GT + P - TP), in percent.
Everything is read off one confusion matrix per horizon, built with a single ``bincount``
on the combined index ``(horizon, gt, pred)``.

Two protocols:

- ``"occworld"`` (default; OccWorld's ``utils/metric_util.py``): every voxel counts; mIoU
  is the mean over the 17 semantic classes 0..16 (``others`` included, OccWorld's
  ``unique_label``), a class absent from the ground truth of the split counting as IoU 100;
  the occupancy IoU follows the same rule (no occupied voxel in the ground truth: 100, even
  where something is predicted).
- ``"occ3d"`` (the Occ3D-nuScenes benchmark): only voxels inside ``mask_camera`` count; a
  class with an empty union (neither in the ground truth nor predicted) is skipped, so mIoU
  is the mean over the remaining classes (``nanmean``).

BEV metrics are the same on the map of each column's top-most non-free label.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from fsfnet.errors import InputError
from fsfnet.labels import CLASS_NAMES, FRAME_INTERVAL_S, FREE, NUM_LABELS, NUM_SEMANTIC

PROTOCOLS: tuple[str, ...] = ("occworld", "occ3d")
SEMANTIC_NAMES: tuple[str, ...] = CLASS_NAMES[:NUM_SEMANTIC]
# OccWorld protocol (5 input + 6 future frames at 2 Hz): 1 s, 2 s, 3 s are future horizons
# 2, 4, 6 (1-based); "avg" is their mean.
SUMMARY_SECONDS: tuple[int, ...] = (1, 2, 3)

Array = np.ndarray | torch.Tensor


@dataclass
class HorizonMetrics:
    """Scores of one future horizon (1-based), percentages in 0..100.

    A per-class value is ``None`` where the protocol skips the class (Occ3D, empty union).
    """

    horizon: int
    seconds: float
    iou: float
    miou: float
    bev_iou: float
    bev_miou: float
    per_class: dict[str, float | None]
    bev_per_class: dict[str, float | None]

    def to_dict(self) -> dict[str, Any]:
        return {
            "horizon": self.horizon,
            "seconds": self.seconds,
            "iou": self.iou,
            "miou": self.miou,
            "bev_iou": self.bev_iou,
            "bev_miou": self.bev_miou,
            "per_class": dict(self.per_class),
            "bev_per_class": dict(self.bev_per_class),
        }


@dataclass
class MetricsReport:
    """All horizons of one method under one protocol, with the 1 s / 2 s / 3 s summary."""

    protocol: str
    samples: int
    horizons: list[HorizonMetrics]
    summary: dict[str, dict[str, float]] = field(default_factory=dict)


def bev_labels(volume: Array) -> Array:
    """Top-most non-free label of each column: ``(..., X, Y, Z)`` -> ``(..., X, Y)``.

    Empty columns are :data:`FREE`. Works on numpy arrays and torch tensors alike.
    """
    if isinstance(volume, torch.Tensor):
        return _bev_torch(volume)
    z = volume.shape[-1]
    occupied = volume != FREE
    top = (z - 1) - np.argmax(occupied[..., ::-1], axis=-1)
    labels = np.take_along_axis(volume, top[..., None], axis=-1)[..., 0]
    return np.where(occupied.any(axis=-1), labels, np.uint8(FREE)).astype(volume.dtype)


def _bev_torch(volume: torch.Tensor) -> torch.Tensor:
    z = volume.shape[-1]
    occupied = volume != FREE
    # argmax over the reversed z axis finds the highest occupied voxel (first maximum)
    top = (z - 1) - torch.flip(occupied, dims=[-1]).to(torch.uint8).argmax(dim=-1)
    labels = torch.gather(volume, -1, top.unsqueeze(-1)).squeeze(-1)
    return torch.where(occupied.any(dim=-1), labels, torch.full_like(labels, FREE))


def iou_from_confusion(
    confusion: np.ndarray, protocol: str = "occworld"
) -> tuple[float, float, np.ndarray]:
    """IoU, mIoU and per-class IoU (percent) from an 18 x 18 ``[gt, pred]`` count matrix.

    Per-class entries the protocol skips are NaN.
    """
    _check_protocol(protocol)
    confusion = np.asarray(confusion, dtype=np.float64)
    tp = np.diag(confusion)
    gt = confusion.sum(axis=1)
    pred = confusion.sum(axis=0)
    union = gt + pred - tp
    with np.errstate(divide="ignore", invalid="ignore"):
        per_class = tp / union
    per_class = per_class[:NUM_SEMANTIC]
    if protocol == "occworld":
        per_class = np.where(gt[:NUM_SEMANTIC] == 0, 1.0, per_class)
        miou = float(per_class.mean())
    else:
        per_class = np.where(union[:NUM_SEMANTIC] == 0, np.nan, per_class)
        miou = float(np.nanmean(per_class)) if np.isfinite(per_class).any() else float("nan")
    # binary occupancy: occupied = any label but free
    occ_tp = confusion[:FREE, :FREE].sum()
    occ_gt = confusion[:FREE, :].sum()
    occ_pred = confusion[:, :FREE].sum()
    occ_union = occ_gt + occ_pred - occ_tp
    if protocol == "occworld" and occ_gt == 0:
        iou = 1.0  # OccWorld scores occupancy as one more class: absent from the truth is 100
    elif occ_union > 0:
        iou = float(occ_tp / occ_union)
    else:
        iou = float("nan")
    return 100.0 * iou, 100.0 * miou, 100.0 * per_class


class OccupancyMetrics:
    """Streaming accumulator of occupancy metrics over a split.

    ``OccupancyMetrics(horizons=4)``; call :meth:`update` per batch and :meth:`compute` at
    the end. Inputs are uint8 label volumes ``(B, F, X, Y, Z)`` as numpy arrays or torch
    tensors (counted on the tensor's device).
    """

    def __init__(
        self,
        horizons: int,
        protocol: str = "occworld",
        frame_interval_s: float = FRAME_INTERVAL_S,
    ) -> None:
        _check_protocol(protocol)
        if not isinstance(horizons, int) or horizons < 1:
            raise InputError(f"horizons must be a positive int, got {horizons!r}")
        self.horizons = horizons
        self.protocol = protocol
        self.frame_interval_s = frame_interval_s
        self.reset()

    def reset(self) -> None:
        """Forget every count."""
        self.confusion = np.zeros((self.horizons, NUM_LABELS, NUM_LABELS), dtype=np.int64)
        self.bev_confusion = np.zeros_like(self.confusion)
        self.samples = 0

    def update(self, pred: Array, gt: Array, mask: Array | None = None) -> None:
        """Add one batch.

        ``pred`` and ``gt``: uint8 ``(B, F, X, Y, Z)`` with ``F == horizons``. ``mask``
        (bool, same shape; e.g. ``mask_camera``) is required by the Occ3D protocol and
        ignored by the OccWorld protocol.
        """
        pred_a = _as_array(pred, "pred")
        gt_a = _as_array(gt, "gt")
        on_gpu = isinstance(pred_a, torch.Tensor)
        if on_gpu:
            gt_a = torch.as_tensor(gt_a).to(pred_a.device)
        elif isinstance(gt_a, torch.Tensor):
            gt_a = gt_a.cpu().numpy()
        if pred_a.ndim != 5 or tuple(pred_a.shape) != tuple(gt_a.shape):
            raise InputError(
                f"pred and gt must both be (B, F, X, Y, Z) of one shape, got "
                f"{tuple(pred_a.shape)} and {tuple(gt_a.shape)}"
            )
        if pred_a.shape[1] != self.horizons:
            raise InputError(f"expected F = {self.horizons} future frames, got {pred_a.shape[1]}")
        valid: Any = None
        if self.protocol == "occ3d":
            if mask is None:
                raise InputError("the occ3d protocol needs mask (mask_camera), got None")
            valid = _as_array(mask, "mask")
            if on_gpu:
                valid = torch.as_tensor(valid).to(pred_a.device).bool()
            elif isinstance(valid, torch.Tensor):
                valid = valid.cpu().numpy()
            if isinstance(valid, np.ndarray):
                valid = valid.astype(bool, copy=False)
            if tuple(valid.shape) != tuple(pred_a.shape):
                raise InputError(
                    f"mask must have the shape of pred {tuple(pred_a.shape)}, "
                    f"got {tuple(valid.shape)}"
                )
        self.confusion += _confusion(pred_a, gt_a, valid)
        if valid is None:
            bev_pred, bev_gt, bev_valid = bev_labels(pred_a), bev_labels(gt_a), None
        else:
            # Occ3D BEV: unseen voxels are free in both; a column counts if any voxel is seen
            bev_pred = bev_labels(_where(valid, pred_a))
            bev_gt = bev_labels(_where(valid, gt_a))
            bev_valid = valid.any(-1)
        self.bev_confusion += _confusion(bev_pred, bev_gt, bev_valid)
        self.samples += int(pred_a.shape[0])

    def compute(self) -> MetricsReport:
        """The scores of every horizon and the 1 s / 2 s / 3 s / avg summary."""
        results = []
        for h in range(self.horizons):
            iou, miou, per_class = iou_from_confusion(self.confusion[h], self.protocol)
            bev_iou, bev_miou, bev_per = iou_from_confusion(self.bev_confusion[h], self.protocol)
            results.append(
                HorizonMetrics(
                    horizon=h + 1,
                    seconds=(h + 1) * self.frame_interval_s,
                    iou=iou,
                    miou=miou,
                    bev_iou=bev_iou,
                    bev_miou=bev_miou,
                    per_class=_named(per_class),
                    bev_per_class=_named(bev_per),
                )
            )
        return MetricsReport(
            protocol=self.protocol,
            samples=self.samples,
            horizons=results,
            summary=summarize(results, self.frame_interval_s),
        )


def summarize(
    horizons: list[HorizonMetrics], frame_interval_s: float = FRAME_INTERVAL_S
) -> dict[str, dict[str, float]]:
    """IoU / mIoU / BEV scores at 1 s, 2 s, 3 s (where the horizon reaches) and their mean."""
    summary: dict[str, dict[str, float]] = {}
    for seconds in SUMMARY_SECONDS:
        index = round(seconds / frame_interval_s) - 1
        if 0 <= index < len(horizons):
            h = horizons[index]
            summary[f"{seconds}s"] = {
                "iou": h.iou,
                "miou": h.miou,
                "bev_iou": h.bev_iou,
                "bev_miou": h.bev_miou,
            }
    if summary:
        keys = ("iou", "miou", "bev_iou", "bev_miou")
        summary["avg"] = {k: float(np.mean([v[k] for v in summary.values()])) for k in keys}
    return summary


def _confusion(pred: Array, gt: Array, valid: Array | None) -> np.ndarray:
    """``(F, 18, 18)`` counts ``[h, gt, pred]`` of ``(B, F, ...)`` label arrays.

    One ``bincount`` per horizon on the combined index ``gt * 18 + pred`` (uint16 on the
    CPU, int32 on a GPU), never a loop over classes.
    """
    _check_labels(pred, "pred")
    _check_labels(gt, "gt")
    cells = NUM_LABELS * NUM_LABELS
    out = np.zeros((pred.shape[1], cells), dtype=np.int64)
    for h in range(pred.shape[1]):
        if isinstance(pred, torch.Tensor) and isinstance(gt, torch.Tensor):
            index_t = gt[:, h].to(torch.int32) * NUM_LABELS + pred[:, h].to(torch.int32)
            if valid is not None:
                index_t = index_t[valid[:, h]]
            out[h] = torch.bincount(index_t.reshape(-1), minlength=cells).cpu().numpy()
        else:
            index = np.asarray(gt[:, h]).astype(np.uint16) * NUM_LABELS + np.asarray(pred[:, h])
            if valid is not None:
                index = index[np.asarray(valid[:, h])]
            out[h] = np.bincount(index.reshape(-1), minlength=cells)
    return out.reshape(-1, NUM_LABELS, NUM_LABELS)


def _check_labels(labels: Array, name: str) -> None:
    """Integer labels in 0..17, else :class:`InputError` naming ``name``."""
    if isinstance(labels, torch.Tensor):
        integer = not (labels.is_floating_point() or labels.is_complex())
        integer = integer and labels.dtype != torch.bool
    else:
        integer = np.issubdtype(labels.dtype, np.integer)
    if not integer:
        raise InputError(f"{name} must hold integer labels (e.g. uint8), got dtype {labels.dtype}")
    if labels.numel() if isinstance(labels, torch.Tensor) else labels.size:
        if int(labels.min()) < 0 or int(labels.max()) >= NUM_LABELS:
            raise InputError(f"{name} labels must be in 0..{NUM_LABELS - 1} (17 = free)")


def _as_array(value: Array, name: str) -> Array:
    """numpy for CPU data (fastest there), torch tensors kept on their GPU."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy() if value.device.type == "cpu" else value
    if isinstance(value, np.ndarray):
        return value
    raise InputError(f"{name} must be a numpy array or torch tensor, got {type(value).__name__}")


def _where(valid: Array, labels: Array) -> Array:
    """``labels`` where ``valid``, free elsewhere."""
    if isinstance(labels, torch.Tensor):
        return torch.where(valid, labels, torch.full_like(labels, FREE))  # type: ignore[arg-type]
    return np.where(valid, labels, np.uint8(FREE))


def _named(values: np.ndarray) -> dict[str, float | None]:
    return {
        name: (None if np.isnan(v) else float(v))
        for name, v in zip(SEMANTIC_NAMES, values, strict=True)
    }


def _check_protocol(protocol: str) -> None:
    if protocol not in PROTOCOLS:
        raise InputError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
