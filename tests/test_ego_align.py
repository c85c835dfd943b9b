"""Ego-aligned histories against drives whose true motion is known."""

from __future__ import annotations

import numpy as np
import pytest

from fsfnet import bevflow
from fsfnet.geometry import yaw_pose
from fsfnet.labels import FREE
from fsfnet.labels import VOXEL_SIZE as VOXEL
from fsfnet.models.ego_align import align_history, alignment_homographies
from fsfnet.testing import drive, random_boxes, render

SHAPE = (64, 64, 16)


def test_the_last_frame_seen_from_future_frame_k_is_bev_flow_filled_by_copying() -> None:
    frames, _ = drive(seed=3, frames=4, shape=SHAPE)
    aligned, covered = align_history(frames[None], steps=3)
    assert aligned.shape == (1, 3, 4, *SHAPE) and covered.shape == (1, 3, 4, 64, 64)
    forecast = bevflow.forecast(frames, steps=3)
    for k in range(3):
        seen = covered[0, k, -1]
        assert 0.2 < seen.mean() < 1.0
        np.testing.assert_array_equal(aligned[0, k, -1][seen], forecast[k][seen])
        np.testing.assert_array_equal(aligned[0, k, -1][~seen], frames[-1][~seen])


def test_an_extended_band_is_the_bev_flow_forecast_with_its_edge_extended() -> None:
    frames, _ = drive(seed=3, frames=4, shape=SHAPE)
    aligned, covered = align_history(frames[None], steps=3, band="extend")
    np.testing.assert_array_equal(covered, align_history(frames[None], steps=3)[1])
    forecast = bevflow.forecast(frames, steps=3, edge="extend")
    np.testing.assert_array_equal(aligned[0, :, -1], forecast)
    assert (aligned[0, :, -1][~covered[0, :, -1]] != FREE).any()
    with pytest.raises(ValueError, match="band must be one of"):
        align_history(frames[None], steps=3, band="free")


def test_a_static_world_driven_at_constant_motion_aligns_onto_the_true_future() -> None:
    # Constant speed and turn rate: H^k extrapolates the motion exactly, so every history
    # frame warped into future frame k shows what frame k shows wherever the warp has data.
    for seed, yaw_rate in ((0, 0.0), (1, 0.08), (2, -0.05)):
        frames = _constant_drive(seed, yaw_rate)
        history, future = frames[:4], frames[4:]
        aligned, covered = align_history(history[None], steps=3)
        for k in range(3):
            for j in range(4):
                inside = covered[0, k, j]
                assert inside.mean() > 0.5
                # nearest sampling at sub-cell error: allow a thin rim of disagreement
                agree = (aligned[0, k, j] == future[k]).all(-1)[inside].mean()
                assert agree > 0.9, (seed, k, j, agree)
        # the raw last frame is much further from the future than its aligned form
        raw = (history[-1] == future[2]).all(-1).mean()
        assert raw < (aligned[0, 2, -1] == future[2]).all(-1)[covered[0, 2, -1]].mean() - 0.1


def test_covered_marks_the_cells_that_came_from_inside_the_grid() -> None:
    frames = _constant_drive(1, 0.05)
    maps = alignment_homographies(frames[:4], steps=2)
    _, covered = align_history(frames[None, :4], steps=2)
    rows, cols = np.mgrid[0:64, 0:64]
    pixels = np.stack([cols.ravel(), rows.ravel(), np.ones(rows.size)])  # (u, v, 1)
    for k in range(2):
        for j in range(4):
            source = np.linalg.inv(maps[k, j]) @ pixels
            u, v = np.rint(source[:2] / source[2])
            inside = ((u >= 0) & (u < 64) & (v >= 0) & (v < 64)).reshape(64, 64)
            # the warp rounds its sample positions as this does, up to exact ties
            assert (covered[0, k, j] == inside).mean() > 0.99
    # older frames seen from further ahead cover less
    assert covered[0, 1, 0].mean() < covered[0, 0, 3].mean()


def _constant_drive(seed: int, yaw_rate: float) -> np.ndarray:
    """Seven frames of a drive through random boxes at 3 cells per frame, turning by
    ``yaw_rate`` radians per frame."""
    rng = np.random.default_rng(seed)
    extent = SHAPE[0] * VOXEL
    boxes = random_boxes(rng, 40, (-extent, 2 * extent), extent, (3.0, 2.0), SHAPE[2])
    step = 1.2  # metres per frame: 3 cells
    poses, x, y, yaw = [], 0.0, 0.0, 0.0
    for _ in range(7):
        poses.append(yaw_pose(x, y, yaw))
        yaw += yaw_rate
        x, y = x + step * np.cos(yaw), y + step * np.sin(yaw)
    return np.stack([render(boxes, p, SHAPE) for p in poses])
