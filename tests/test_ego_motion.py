"""The ego motion from past poses (fsfnet.ego_motion) and where the model uses it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fsfnet import bevflow
from fsfnet.config import FSFNetConfig
from fsfnet.ego_motion import (
    ego_steps,
    future_motion,
    motions_of_steps,
    past_positions,
    step_homographies,
    window_homographies,
)
from fsfnet.errors import InputError
from fsfnet.evaluate.methods import build_method, display_name, input_baseline
from fsfnet.geometry import (
    homography_from_motion,
    relative_motions,
    trajectory_in_frame,
    yaw_pose,
)
from fsfnet.labels import CLASS_NAMES, FREE
from fsfnet.models.ego_align import align_history, alignment_homographies, history_homographies
from fsfnet.models.fsfnet import FSFNet
from fsfnet.testing import drive

GRID = (32, 32, 8)


def _poses(xs: list[float], ys: list[float], yaws: list[float]) -> np.ndarray:
    return np.stack([yaw_pose(x, y, a) for x, y, a in zip(xs, ys, yaws, strict=True)])


def _accelerating(frames: int, v0: float = 4.0, accel: float = 2.0, yaw: float = 0.3):
    """Poses of an ego on a straight line (heading ``yaw``) at constant acceleration, 0.5 s
    apart."""
    t = 0.5 * np.arange(frames)
    s = v0 * t + 0.5 * accel * t**2
    return _poses(list(s * np.cos(yaw)), list(s * np.sin(yaw)), [yaw] * frames)


def test_ego_steps_are_the_egos_own_moves_and_invert() -> None:
    # from (1, 2) heading 90 degrees, 3 m ahead is +y; then 0.1 rad more to the left
    poses = _poses([1.0, 1.0], [2.0, 5.0], [np.pi / 2, np.pi / 2 + 0.1])
    steps = ego_steps(relative_motions(poses))
    np.testing.assert_allclose(steps, [[3.0, 0.0, 0.1]], atol=1e-12)
    moves = np.array([[2.0, -0.5, 0.2], [0.0, 0.0, 0.0], [-1.0, 0.3, -0.05]])
    np.testing.assert_allclose(ego_steps(motions_of_steps(moves)), moves, atol=1e-12)


def test_constant_acceleration_is_extrapolated_exactly() -> None:
    rel = relative_motions(_accelerating(8))  # (7, 4, 4): 3 past and 4 future steps
    np.testing.assert_allclose(future_motion(rel[:3], 4), rel[3:], atol=1e-9)
    # a batch gives one forecast per window
    batch = future_motion(np.stack([rel[:3], rel[1:4]]), 3)
    np.testing.assert_allclose(batch[1], rel[4:7], atol=1e-9)


def test_a_steady_turn_stays_a_steady_turn_and_one_step_is_constant_velocity() -> None:
    yaws = [0.1 * k for k in range(7)]
    xs, ys = [0.0], [0.0]
    for a in yaws[:-1]:  # 3 m per frame along the heading it had
        xs.append(xs[-1] + 3 * np.cos(a))
        ys.append(ys[-1] + 3 * np.sin(a))
    rel = relative_motions(_poses(xs, ys, yaws))
    np.testing.assert_allclose(future_motion(rel[:3], 3), rel[3:], atol=1e-9)
    np.testing.assert_allclose(future_motion(rel[2:3], 2), rel[2:4], atol=1e-9)


def test_a_braking_ego_stops_and_then_stands() -> None:
    past = motions_of_steps(np.array([[3.0, 0.2, 0.05], [2.0, 0.3, 0.1]]))
    coming = ego_steps(future_motion(past, 4))
    np.testing.assert_allclose(coming[0], [1.0, 0.4, 0.15], atol=1e-12)
    np.testing.assert_allclose(coming[1:], 0.0, atol=1e-12)  # no reversing, sliding, turning
    backing = motions_of_steps(np.array([[-1.0, 0.0, 0.0], [-0.5, 0.0, 0.0]]))
    np.testing.assert_allclose(ego_steps(future_motion(backing, 2))[:, 0], [0.0, 0.0], atol=1e-12)


def test_past_positions_are_the_history_trajectory_of_the_poses() -> None:
    poses = _accelerating(5, yaw=0.7)
    poses[2] = yaw_pose(3.0, 2.5, 0.9)  # one frame off the line, turned
    expected = trajectory_in_frame(poses[:4], 3)  # (4, 2), what a sample's history_traj is
    np.testing.assert_allclose(
        past_positions(relative_motions(poses[:4])[None])[0], expected, atol=1e-5
    )


def test_bad_past_motion_is_refused() -> None:
    with pytest.raises(InputError, match="P >= 1"):
        future_motion(np.zeros((0, 4, 4)), 2)
    with pytest.raises(InputError, match="finite"):
        future_motion(np.full((2, 4, 4), np.nan), 2)
    with pytest.raises(InputError, match="steps"):
        future_motion(np.tile(np.eye(4), (2, 1, 1)), 0)


def test_window_homographies_are_the_past_then_the_extrapolated_steps() -> None:
    rel = relative_motions(_accelerating(8))
    homs = window_homographies(rel[None, :3], 4, GRID)
    assert homs.shape == (1, 7, 3, 3)
    expected = [homography_from_motion(r, GRID) for r in rel]
    np.testing.assert_allclose(homs[0], expected, atol=1e-9)
    np.testing.assert_allclose(step_homographies(rel[:2], GRID), expected[:2], atol=1e-12)


def test_alignment_chains_the_given_steps_into_every_future_frame() -> None:
    history = np.zeros((4, *GRID), dtype=np.uint8)
    moves = np.array([[1.0, 0.1, 0.02 * k] for k in range(1, 7)])  # six distinct steps
    motion = step_homographies(motions_of_steps(moves), GRID)  # (6, 3, 3): frame i -> i + 1
    maps = alignment_homographies(history, 3, motion)  # (3, 4, 3, 3)
    for k in range(1, 4):
        for j in range(4):
            expected = np.eye(3)
            for i in range(j, 3 + k):  # frame j -> frame 3 + k, one step after another
                expected = motion[i] @ expected
            np.testing.assert_allclose(maps[k - 1, j], expected / expected[2, 2], atol=1e-9)


def test_alignment_from_a_given_motion_equals_the_estimated_alignment_it_repeats() -> None:
    history, _ = drive(0, 4, (48, 48, 8))  # a drive through boxes: the pairs move
    pairs = history_homographies(history)  # (4, 3, 3), entry 0 the identity
    assert not np.allclose(pairs[1:], np.eye(3), atol=1e-3)
    motion = np.concatenate([pairs[1:], np.repeat(pairs[-1:], 3, axis=0)])  # (6, 3, 3)
    np.testing.assert_allclose(
        alignment_homographies(history, 3, motion), alignment_homographies(history, 3), atol=1e-9
    )


def _window(frames: int = 8) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    labels = rng.integers(0, 18, size=(1, 4, *GRID), dtype=np.uint8)
    return {
        "history": labels,
        "future": labels,
        "rel_motion": relative_motions(_accelerating(frames, v0=3.0, accel=1.5))[None],
    }


def test_the_past_pose_baseline_forecasts_what_the_true_future_motion_gives() -> None:
    # an ego at constant acceleration: extrapolating its past is its future
    batch = _window()
    poses = build_method("bevflow-poses").predict(batch).labels
    known = build_method("bevflow", ego_motion=True).predict(batch).labels
    estimated = build_method("bevflow").predict(batch).labels
    np.testing.assert_array_equal(poses, known)
    assert poses.shape == (1, 4, *GRID) and not np.array_equal(poses, estimated)


def test_the_per_object_past_pose_baseline_carries_the_movers_on() -> None:
    # an ego standing on a road while a car drives by 2 cells a frame: the per-object flow
    # carries the car on, the single homography leaves it where it was last seen
    frames = np.full((1, 8, *GRID), FREE, dtype=np.uint8)
    frames[..., 0] = CLASS_NAMES.index("driveable_surface")
    for t in range(8):
        frames[0, t, 4 + 2 * t : 9 + 2 * t, 10:13, 1:3] = CLASS_NAMES.index("car")
    standing = relative_motions(_accelerating(8, v0=0.0, accel=0.0))[None]
    batch = {"history": frames[:, :4], "future": frames[:, 4:], "rel_motion": standing}
    per_object = build_method("bevflow-instances-poses").predict(batch).labels
    np.testing.assert_array_equal(per_object, frames[:, 4:])
    single = build_method("bevflow-poses").predict(batch).labels
    np.testing.assert_array_equal(single, np.repeat(frames[:, 3:4], 4, axis=1))


def test_the_margins_are_taken_against_the_bev_flow_the_model_reads() -> None:
    assert input_baseline(past_poses=True, bev_motion="instances") == "bevflow-instances-poses"
    assert input_baseline(past_poses=True, bev_motion="last-pair") == "bevflow-poses"
    assert input_baseline(past_poses=False, bev_motion="instances") == "bevflow-instances"
    assert input_baseline(past_poses=False, bev_motion="last-pair") == "bevflow"
    assert input_baseline(True, "instances", "extend") == "bevflow-instances-poses-edge"
    assert input_baseline(False, "last-pair", "extend") == "bevflow-edge"
    tiny = FSFNetConfig.preset("tiny")
    reads = input_baseline(tiny.data.past_poses, tiny.fusion.bev_motion, tiny.fusion.bev_edge)
    assert reads == "bevflow-instances-poses-edge"
    assert display_name(reads) == "BEV-Flow (per object, past poses, edge extended)"
    assert display_name("bevflow-edge") == "BEV-Flow (edge extended)"


def test_an_edge_baseline_is_its_bev_flow_with_the_band_extended() -> None:
    batch = _window()
    history, past = batch["history"], batch["rel_motion"][:, :3]
    coming = future_motion(past, 4)
    for name, motion in (("bevflow-instances-poses", "instances"), ("bevflow-poses", "last-pair")):
        labels = build_method(f"{name}-edge").predict(batch).labels
        expected = bevflow.forecast(history, 4, motion, coming, edge="extend")  # type: ignore[arg-type]
        np.testing.assert_array_equal(labels, expected)
        assert not np.array_equal(labels, build_method(name).predict(batch).labels)
    with pytest.raises(InputError, match="unknown method 'copy-edge'"):
        build_method("copy-edge")


def _model() -> FSFNet:
    torch.manual_seed(0)
    cfg = FSFNetConfig.preset("tiny").override([f"data.grid={list(GRID)}"])
    assert cfg.data.past_poses  # the demo's preset reads the past poses
    return FSFNet(cfg)


def test_the_model_extrapolates_the_past_motion_it_is_given() -> None:
    model, batch = _model(), _window()
    history, past = batch["history"], batch["rel_motion"][:, :3]
    coming = future_motion(past, 4)
    bev = model.forecast(history, variant="bevflow", past_motion=past)
    motion, edge = model.cfg.fusion.bev_motion, model.cfg.fusion.bev_edge
    expected_bev = bevflow.forecast(history, 4, motion, coming, edge=edge)  # type: ignore[arg-type]
    np.testing.assert_array_equal(bev, expected_bev)
    frames, _ = model.vq.aligned(torch.from_numpy(history).long(), past)
    band = model.cfg.predictor.aligned_band
    expected, _ = align_history(history, 4, window_homographies(past, 4, GRID), band)
    np.testing.assert_array_equal(frames.numpy(), expected)
    assert not np.array_equal(expected, align_history(history, 4, band=band)[0])  # not estimated
    # one sequence takes (H - 1, 4, 4); the full forecast runs with it
    one = model.forecast(history[0], past_motion=past[0])
    assert one.shape == (4, *GRID) and one.dtype == np.uint8
    # the planning head reads the past positions the poses give, as history_traj would
    traj = past_positions(past)[0]
    _, planned = model.forecast(history[0], return_traj=True, past_motion=past[0])
    _, given = model.forecast(history[0], return_traj=True, history_traj=traj, past_motion=past[0])
    np.testing.assert_array_equal(planned, given)


def test_the_model_warns_without_past_motion_and_checks_its_shape() -> None:
    model, batch = _model(), _window()
    with pytest.warns(UserWarning, match="past ego poses"):
        model.forecast(batch["history"], variant="bevflow")
    with pytest.raises(InputError, match="past_motion must be"):
        model.forecast(batch["history"], past_motion=batch["rel_motion"])  # all 7 steps
    bad = batch["rel_motion"][:, :3].copy()
    bad[0, 0, 0, 0] = np.inf
    with pytest.raises(InputError, match="finite"):
        model.forecast(batch["history"], past_motion=bad)
