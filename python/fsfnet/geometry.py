"""Ego poses, relative motions and the grid homographies they induce.

Conventions (docs/internals.md): a pose ``E`` is a 4x4 ego-to-global matrix; the relative
motion ``inv(E_to) @ E_from`` maps a static point from the ``E_from`` ego frame to the
``E_to`` ego frame; grid pixels are ``(u, v) = (axis-1 index, axis-0 index)`` with the ego at
the grid centre, x forward along axis 0 and y left along axis 1.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fsfnet.errors import InputError
from fsfnet.labels import VOXEL_SIZE


def _as_array(value: object, shape: tuple[int, ...], name: str) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != shape:
        raise InputError(f"{name} must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise InputError(f"{name} must be finite (no NaN or inf)")
    return array


def quaternion_to_matrix(q_wxyz: Sequence[float] | np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion ``(w, x, y, z)``; it need not be unit length."""
    q = _as_array(q_wxyz, (4,), "q_wxyz")
    norm = np.linalg.norm(q)
    if norm < 1e-12:
        raise InputError("q_wxyz must be a non-zero quaternion")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of a rotation matrix (3, 3)."""
    r = _as_array(rotation, (3, 3), "rotation")
    trace = np.trace(r)
    if trace > 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    quat = np.asarray(q)
    return quat if quat[0] >= 0 else -quat


def pose_matrix(
    translation: Sequence[float] | np.ndarray, rotation_wxyz: Sequence[float] | np.ndarray
) -> np.ndarray:
    """4x4 ego-to-global pose from a translation (3,) and a quaternion ``(w, x, y, z)``."""
    pose = np.eye(4)
    pose[:3, :3] = quaternion_to_matrix(rotation_wxyz)
    pose[:3, 3] = _as_array(translation, (3,), "translation")
    return pose


def yaw_pose(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    """4x4 pose of a planar motion: position ``(x, y, z)`` and heading ``yaw`` (radians)."""
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:3, 3] = [x, y, z]
    return pose


def relative_motion(pose_from: np.ndarray, pose_to: np.ndarray) -> np.ndarray:
    """``inv(pose_to) @ pose_from``: maps static points from one ego frame to the other."""
    e_from = _as_array(pose_from, (4, 4), "pose_from")
    e_to = _as_array(pose_to, (4, 4), "pose_to")
    return np.linalg.inv(e_to) @ e_from


def relative_motions(poses: np.ndarray) -> np.ndarray:
    """(T - 1, 4, 4) motions between consecutive poses of a (T, 4, 4) sequence."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise InputError(f"poses must have shape (T, 4, 4), got {poses.shape}")
    return np.linalg.inv(poses[1:]) @ poses[:-1]


def trajectory_in_frame(poses: np.ndarray, ref_index: int) -> np.ndarray:
    """(T, 2) float32 xy positions of every pose's origin in the ego frame of ``ref_index``."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise InputError(f"poses must have shape (T, 4, 4), got {poses.shape}")
    if not -len(poses) <= ref_index < len(poses):
        raise InputError(f"ref_index must index the {len(poses)} poses, got {ref_index}")
    local = np.linalg.inv(poses[ref_index]) @ poses  # (T, 4, 4)
    return local[:, :2, 3].astype(np.float32)


def pixel_to_metric(grid_shape: Sequence[int], voxel_size: float = VOXEL_SIZE) -> np.ndarray:
    """3x3 matrix taking a pixel ``(u, v, 1)`` to the metric ego point ``(x, y, 1)``."""
    if len(grid_shape) < 2 or min(grid_shape[:2]) < 1:
        raise InputError(f"grid_shape must start with two positive sizes, got {grid_shape}")
    if not voxel_size > 0:
        raise InputError(f"voxel_size must be positive, got {voxel_size}")
    size_x, size_y = grid_shape[0], grid_shape[1]
    x0 = -size_x * voxel_size / 2 + voxel_size / 2  # centre of voxel 0 on axis 0
    y0 = -size_y * voxel_size / 2 + voxel_size / 2
    return np.array([[0.0, voxel_size, x0], [voxel_size, 0.0, y0], [0.0, 0.0, 1.0]])


def homography_from_motion(
    rel: np.ndarray, grid_shape: Sequence[int], voxel_size: float = VOXEL_SIZE
) -> np.ndarray:
    """Grid homography (docs/contracts.md convention) of a relative ego motion ``rel`` (4, 4).

    ``rel`` maps static points from the ego frame of frame t-1 to that of frame t; the result
    maps a pixel of frame t-1 to where that ground point appears in frame t. Only the planar
    part (rotation about z and the xy translation) is used, as BEV flow does.
    """
    motion = _as_array(rel, (4, 4), "rel")
    planar = np.eye(3)
    yaw = np.arctan2(motion[1, 0], motion[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    planar[:2, :2] = [[c, -s], [s, c]]
    planar[:2, 2] = motion[:2, 3]
    to_metric = pixel_to_metric(grid_shape, voxel_size)
    h = np.linalg.inv(to_metric) @ planar @ to_metric
    return h / h[2, 2]
