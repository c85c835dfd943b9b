"""Poses, relative motions and grid homographies on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from fsfnet.errors import InputError
from fsfnet.geometry import (
    homography_from_motion,
    matrix_to_quaternion,
    pose_matrix,
    quaternion_to_matrix,
    relative_motion,
    relative_motions,
    trajectory_in_frame,
    yaw_pose,
)


def apply(h: np.ndarray, u: float, v: float) -> tuple[float, float]:
    p = h @ np.array([u, v, 1.0])
    return p[0] / p[2], p[1] / p[2]


def test_quaternion_of_a_yaw_rotation() -> None:
    angle = np.deg2rad(30)
    q = [np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)]
    expected = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    np.testing.assert_allclose(quaternion_to_matrix(q), expected, atol=1e-12)
    np.testing.assert_allclose(matrix_to_quaternion(np.array(expected)), q, atol=1e-12)


def test_quaternion_round_trip_near_180_degrees() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q *= np.sign(q[0])
        np.testing.assert_allclose(matrix_to_quaternion(quaternion_to_matrix(q)), q, atol=1e-9)
    flip = np.diag([-1.0, -1.0, 1.0])  # yaw of 180 degrees: trace -1
    np.testing.assert_allclose(quaternion_to_matrix(matrix_to_quaternion(flip)), flip, atol=1e-12)


def test_relative_motion_moves_static_points_into_the_new_frame() -> None:
    e0 = pose_matrix([10.0, 5.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    e1 = yaw_pose(12.0, 5.0, np.pi / 2)
    point_global = np.array([13.0, 5.0, 0.0, 1.0])
    in_0 = np.linalg.inv(e0) @ point_global
    in_1 = relative_motion(e0, e1) @ in_0
    np.testing.assert_allclose(in_1, np.linalg.inv(e1) @ point_global, atol=1e-12)
    np.testing.assert_allclose(relative_motions(np.stack([e0, e1]))[0], relative_motion(e0, e1))


def test_trajectory_in_frame_of_a_turning_ego() -> None:
    poses = np.stack([yaw_pose(0, 0, 0), yaw_pose(2, 0, np.pi / 2), yaw_pose(2, 3, np.pi / 2)])
    np.testing.assert_allclose(trajectory_in_frame(poses, 1), [[0, 2], [0, 0], [3, 0]], atol=1e-6)


def test_forward_motion_shifts_pixels_back_along_axis_0() -> None:
    # The ego drives 4 m forward: a static point ahead appears 4 m (10 cells) closer.
    rel = relative_motion(yaw_pose(0, 0, 0), yaw_pose(4, 0, 0))
    h = homography_from_motion(rel, (200, 200, 16))
    assert apply(h, 120.0, 150.0) == pytest.approx((120.0, 140.0))
    assert h[2, 2] == 1.0


def test_left_turn_rotates_points_to_the_right() -> None:
    # After a 90 degree left turn in place, a point 10 m ahead is 10 m to the right (y = -10).
    rel = relative_motion(yaw_pose(0, 0, 0), yaw_pose(0, 0, np.pi / 2))
    h = homography_from_motion(rel, (200, 200, 16))
    # x = 10 m ahead: v = (10 + 40) / 0.4 - 0.5 = 124.5, u = 99.5 (y = 0).
    # After the turn: x = 0 -> v = 99.5, y = -10 -> u = 74.5.
    assert apply(h, 99.5, 124.5) == pytest.approx((74.5, 99.5))


def test_bad_inputs_raise_input_errors() -> None:
    with pytest.raises(InputError, match="rel"):
        homography_from_motion(np.eye(3), (200, 200, 16))
    with pytest.raises(InputError, match="finite"):
        pose_matrix([np.nan, 0, 0], [1, 0, 0, 0])
    with pytest.raises(InputError, match="non-zero"):
        quaternion_to_matrix([0, 0, 0, 0])
