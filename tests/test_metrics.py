"""Occupancy metrics against hand-computed cases and a plain NumPy per-class reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fsfnet.errors import InputError
from fsfnet.labels import FREE, NUM_SEMANTIC
from fsfnet.metrics import OccupancyMetrics, bev_labels, iou_from_confusion


def _free(shape: tuple[int, ...]) -> np.ndarray:
    return np.full(shape, FREE, dtype=np.uint8)


def _reference(
    preds: list[np.ndarray], gts: list[np.ndarray], masks: list[np.ndarray] | None, protocol: str
) -> tuple[list[float], list[float], list[list[float]]]:
    """Per-horizon IoU, mIoU, per-class IoU with explicit per-class loops (percent)."""
    horizons = preds[0].shape[1]
    ious, mious, classes = [], [], []
    for h in range(horizons):
        p = np.concatenate([x[:, h].ravel() for x in preds])
        g = np.concatenate([x[:, h].ravel() for x in gts])
        if masks is not None:
            m = np.concatenate([x[:, h].ravel() for x in masks])
            p, g = p[m], g[m]
        per_class = []
        for c in range(NUM_SEMANTIC):
            tp = np.sum((p == c) & (g == c))
            union = np.sum((p == c) | (g == c))
            if protocol == "occworld":
                per_class.append(1.0 if np.sum(g == c) == 0 else tp / union)
            else:
                per_class.append(np.nan if union == 0 else tp / union)
        tp = np.sum((p != FREE) & (g != FREE))
        union = np.sum((p != FREE) | (g != FREE))
        ious.append(100 * tp / union)
        mious.append(100 * np.nanmean(per_class))
        classes.append([100 * v for v in per_class])
    return ious, mious, classes


def _reference_bev(volume: np.ndarray) -> np.ndarray:
    out = _free(volume.shape[:-1])
    for index in np.ndindex(*volume.shape[:-1]):
        for z in range(volume.shape[-1] - 1, -1, -1):
            if volume[(*index, z)] != FREE:
                out[index] = volume[(*index, z)]
                break
    return out


def test_hand_computed_tp_fp_fn() -> None:
    gt = _free((1, 1, 4, 1, 1))
    pred = _free((1, 1, 4, 1, 1))
    gt[0, 0, :3, 0, 0] = 4  # three car voxels
    pred[0, 0, 0, 0, 0] = 4  # TP
    pred[0, 0, 1, 0, 0] = 10  # car predicted as truck: FN for car, FP for truck
    pred[0, 0, 3, 0, 0] = 4  # FP for car
    metrics = OccupancyMetrics(horizons=1)
    metrics.update(pred, gt)
    result = metrics.compute().horizons[0]
    # car: TP 1, GT 3, P 2 -> 1 / 4; truck is absent from the ground truth, so OccWorld
    # counts it as IoU 1 although it was predicted; so is every other absent class
    assert result.per_class["car"] == pytest.approx(25.0)
    assert result.per_class["truck"] == pytest.approx(100.0)
    assert result.per_class["bus"] == pytest.approx(100.0)
    assert result.miou == pytest.approx((25.0 + 16 * 100.0) / 17)
    # occupancy: gt occupied {0,1,2}, pred occupied {0,1,3}: TP 2, union 4
    assert result.iou == pytest.approx(50.0)


def test_an_empty_truth_scores_occupancy_as_occworld_does() -> None:
    gt = _free((1, 1, 4, 1, 1))  # nothing occupied in the whole split
    pred = _free((1, 1, 4, 1, 1))
    pred[0, 0, 1, 0, 0] = 4  # one false positive
    scores = {}
    for protocol in ("occworld", "occ3d"):
        metrics = OccupancyMetrics(horizons=1, protocol=protocol)
        metrics.update(pred, gt, np.ones(gt.shape, bool))
        scores[protocol] = metrics.compute().horizons[0].iou
    # OccWorld's occupancy IoU is a class like the others: absent from the truth -> 100;
    # Occ3D's is TP / union = 0 / 1
    assert scores == {"occworld": pytest.approx(100.0), "occ3d": pytest.approx(0.0)}


def test_counts_are_summed_over_the_split_not_averaged_per_batch() -> None:
    metrics = OccupancyMetrics(horizons=1)
    gt = _free((1, 1, 2, 1, 1))
    gt[..., 0, 0, 0] = 4
    pred = gt.copy()
    metrics.update(pred, gt)  # car IoU 1 / 1
    gt2 = _free((1, 1, 2, 1, 1))
    gt2[..., :, 0, 0] = 4
    pred2 = _free((1, 1, 2, 1, 1))
    metrics.update(pred2, gt2)  # car IoU 0 / 2
    # summed: TP 1, union 3 -> 33.3 (a per-batch mean would give 50)
    assert metrics.compute().horizons[0].per_class["car"] == pytest.approx(100 / 3)


def test_occ3d_uses_mask_and_skips_empty_classes() -> None:
    gt = _free((1, 1, 4, 1, 1))
    pred = _free((1, 1, 4, 1, 1))
    gt[0, 0, 0, 0, 0] = 4
    pred[0, 0, 0, 0, 0] = 4
    gt[0, 0, 1, 0, 0] = 7  # a pedestrian the camera never saw
    pred[0, 0, 2, 0, 0] = 10  # predicted truck, visible, not in gt -> IoU 0, not skipped
    mask = np.ones(gt.shape, dtype=bool)
    mask[0, 0, 1, 0, 0] = False
    metrics = OccupancyMetrics(horizons=1, protocol="occ3d")
    metrics.update(pred, gt, mask)
    report = metrics.compute()
    result = report.horizons[0]
    assert report.protocol == "occ3d"
    assert result.per_class["car"] == pytest.approx(100.0)
    assert result.per_class["pedestrian"] is None  # masked away -> empty union -> skipped
    assert result.per_class["truck"] == pytest.approx(0.0)
    assert result.miou == pytest.approx(50.0)  # mean of car and truck only
    assert result.iou == pytest.approx(50.0)  # occupied: TP {0}, union {0, 2}


def test_occ3d_requires_a_mask() -> None:
    gt = _free((1, 1, 2, 2, 2))
    with pytest.raises(InputError, match="mask"):
        OccupancyMetrics(horizons=1, protocol="occ3d").update(gt, gt)


@pytest.mark.parametrize("protocol", ["occworld", "occ3d"])
def test_matches_numpy_reference_on_random_volumes(protocol: str) -> None:
    rng = np.random.default_rng(0)
    metrics = OccupancyMetrics(horizons=3, protocol=protocol)
    preds, gts, masks = [], [], []
    for _ in range(3):
        shape = (2, 3, 10, 9, 6)
        gt = rng.choice(18, size=shape, p=[0.02] * 8 + [0.0] + [0.02] * 8 + [0.68]).astype(
            np.uint8
        )  # class 8 absent from every ground truth
        pred = np.where(rng.random(shape) < 0.6, gt, rng.integers(0, 18, shape)).astype(np.uint8)
        mask = rng.random(shape) < 0.7
        metrics.update(torch.from_numpy(pred), gt, mask)
        preds.append(pred)
        gts.append(gt)
        masks.append(mask)
    report = metrics.compute()
    ious, mious, classes = _reference(preds, gts, masks if protocol == "occ3d" else None, protocol)
    for h, result in enumerate(report.horizons):
        assert result.iou == pytest.approx(ious[h])
        assert result.miou == pytest.approx(mious[h])
        got = [np.nan if v is None else v for v in result.per_class.values()]
        np.testing.assert_allclose(got, classes[h])
    if protocol == "occworld":
        bev_p = [_reference_bev(p) for p in preds]
        bev_g = [_reference_bev(g) for g in gts]
        b_ious, b_mious, _ = _reference(
            [p[..., None] for p in bev_p], [g[..., None] for g in bev_g], None, protocol
        )
        assert [r.bev_iou for r in report.horizons] == pytest.approx(b_ious)
        assert [r.bev_miou for r in report.horizons] == pytest.approx(b_mious)


def test_bev_labels_takes_top_most_non_free() -> None:
    vol = _free((2, 1, 4))
    vol[0, 0, 0] = 11  # road at the bottom
    vol[0, 0, 2] = 4  # car above it
    vol[0, 0, 3] = FREE
    assert bev_labels(vol)[:, 0].tolist() == [4, FREE]
    assert bev_labels(torch.from_numpy(vol))[:, 0].tolist() == [4, FREE]
    rng = np.random.default_rng(1)
    random = rng.choice([3, 11, 17], size=(5, 6, 7)).astype(np.uint8)
    np.testing.assert_array_equal(bev_labels(random), _reference_bev(random))
    np.testing.assert_array_equal(bev_labels(torch.from_numpy(random)).numpy(), bev_labels(random))


def test_bev_hand_case() -> None:
    gt = _free((1, 1, 2, 1, 3))
    pred = _free((1, 1, 2, 1, 3))
    gt[0, 0, 0, 0, :2] = (11, 4)  # column 0: car on road -> car
    pred[0, 0, 0, 0, 0] = 11  # column 0 predicted road only -> road
    gt[0, 0, 1, 0, 0] = 11  # column 1: road
    pred[0, 0, 1, 0, 0] = 11
    metrics = OccupancyMetrics(horizons=1)
    metrics.update(pred, gt)
    result = metrics.compute().horizons[0]
    assert result.bev_iou == pytest.approx(100.0)  # both columns occupied in both
    assert result.bev_per_class["car"] == pytest.approx(0.0)
    assert result.bev_per_class["driveable_surface"] == pytest.approx(50.0)


def test_summary_at_one_two_three_seconds() -> None:
    gt = _free((1, 6, 2, 1, 1))
    gt[:, :, 0] = 4
    pred = gt.copy()
    pred[:, 3:, 0] = FREE  # horizons 4..6 miss the car
    metrics = OccupancyMetrics(horizons=6)
    metrics.update(pred, gt)
    summary = metrics.compute().summary
    assert summary["1s"]["iou"] == pytest.approx(100.0)  # horizon 2
    assert summary["2s"]["iou"] == pytest.approx(0.0)  # horizon 4
    assert summary["3s"]["iou"] == pytest.approx(0.0)
    assert summary["avg"]["iou"] == pytest.approx(100 / 3)
    short = OccupancyMetrics(horizons=1)
    short.update(pred[:, :1], gt[:, :1])
    assert short.compute().summary == {}


def test_confusion_helper_and_bad_input() -> None:
    confusion = np.zeros((18, 18))
    confusion[4, 4] = 3
    confusion[4, 17] = 1
    iou, _, per_class = iou_from_confusion(confusion)
    assert per_class[4] == pytest.approx(75.0)
    assert iou == pytest.approx(75.0)
    with pytest.raises(InputError, match="protocol"):
        OccupancyMetrics(horizons=1, protocol="kitti")
    with pytest.raises(InputError, match="labels"):
        OccupancyMetrics(horizons=1).update(np.full((1, 1, 1, 1, 1), 18, np.uint8), _free((1,) * 5))
    with pytest.raises(InputError, match="future frames"):
        OccupancyMetrics(horizons=2).update(_free((1,) * 5), _free((1,) * 5))


@pytest.mark.parametrize(
    "bad",
    [
        np.full((1, 1, 2, 1, 1), -1, np.int64),  # negative: would wrap or crash bincount
        np.full((1, 1, 2, 1, 1), 3.0, np.float32),  # float labels
        torch.full((1, 1, 2, 1, 1), -1, dtype=torch.int64),
        torch.full((1, 1, 2, 1, 1), 3.0),
    ],
)
def test_labels_must_be_non_negative_integers(bad: object) -> None:
    with pytest.raises(InputError, match="pred"):
        OccupancyMetrics(horizons=1).update(bad, _free((1, 1, 2, 1, 1)))  # type: ignore[arg-type]
    with pytest.raises(InputError, match="gt"):
        OccupancyMetrics(horizons=1).update(_free((1, 1, 2, 1, 1)), bad)  # type: ignore[arg-type]


def test_torch_path_equals_numpy_path() -> None:
    from fsfnet.metrics import _confusion

    rng = np.random.default_rng(2)
    pred = rng.integers(0, 18, (2, 3, 5, 4, 3)).astype(np.uint8)
    gt = rng.integers(0, 18, (2, 3, 5, 4, 3)).astype(np.uint8)
    valid = rng.random(pred.shape) < 0.5
    want = _confusion(pred, gt, valid)
    got = _confusion(torch.from_numpy(pred), torch.from_numpy(gt), torch.from_numpy(valid))
    np.testing.assert_array_equal(got, want)
    assert want.sum() == valid.sum()
