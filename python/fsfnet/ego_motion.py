"""The ego's future motion from its past poses, at constant acceleration.

BEV flow as the paper has it estimates the ego motion from the frames (the homography of the
last two height maps) and repeats it for every future step. Two things limit that: the
estimate from 0.4 m label maps is off by 0.18 m per step on average on the synthetic town
(0.44 cells, with failures of metres), and the ego does not keep its speed (it brakes and
accelerates at 1-4 m/s^2, 0.5-1 m per step after 0.5 s). Given the true future motion, BEV
flow gains 6-11 mIoU points on the demo's test scenes; given the true past and this module's
extrapolation, 5-6 (docs/internals.md). A vehicle always knows its own past poses (Occ3D's
infos carry them, as every window's ``rel_motion``), so a model that reads them
(``data.past_poses``) forecasts the ego with them.

The extrapolation works on the ego's own step between two frames: forward and leftward
distance and turn (metres, radians) in the earlier frame's ego coordinates. Each future step
is the last step plus, per step ahead, the last change of step (constant acceleration and
constant change of turn rate); the forward distance never changes sign (a braking ego stops,
it does not reverse), which measured 1.1 mIoU better at Next-4, and an ego that has stopped
so stands: no sideways move, no turn. With one past step it is the constant-velocity
forecast.

Conventions (docs/contracts.md): ``rel[t] = inv(E[t + 1]) @ E[t]`` maps static points from
ego frame t to ego frame t + 1; a step's ego increment is its inverse.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from numbers import Integral
from typing import Any

import numpy as np

from fsfnet.arrays import host
from fsfnet.errors import InputError
from fsfnet.geometry import VOXEL_SIZE, homography_from_motion


def past_ego_motion(batch: Mapping[str, Any], history: int) -> np.ndarray:
    """A batch's past ego motion ``rel_motion[:, :H - 1]``, float64 ``(B, H - 1, 4, 4)``."""
    if "rel_motion" not in batch:
        raise InputError("past ego poses need batch['rel_motion'] (B, H + F - 1, 4, 4)")
    return np.asarray(host(batch["rel_motion"]), dtype=np.float64)[:, : history - 1]


def ego_steps(rel: np.ndarray) -> np.ndarray:
    """Relative motions ``(..., 4, 4)`` -> the ego's own steps ``(..., 3)``: forward, left
    (metres) and turn (radians), in the earlier frame's ego coordinates."""
    rel = np.asarray(rel, dtype=np.float64)
    yaw = np.arctan2(rel[..., 1, 0], rel[..., 0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    tx, ty = rel[..., 0, 3], rel[..., 1, 3]
    # the inverse of the planar part [R(yaw) t]: [R(-yaw), -R(-yaw) t]
    forward = -(c * tx + s * ty)
    left = -(-s * tx + c * ty)
    return np.stack([forward, left, -yaw], axis=-1)


def motions_of_steps(steps: np.ndarray) -> np.ndarray:
    """Inverse of :func:`ego_steps`: ego steps ``(..., 3)`` -> planar relative motions
    ``(..., 4, 4)`` (no height, pitch or roll)."""
    steps = np.asarray(steps, dtype=np.float64)
    forward, left, turn = steps[..., 0], steps[..., 1], steps[..., 2]
    c, s = np.cos(turn), np.sin(turn)
    rel = np.zeros((*steps.shape[:-1], 4, 4))
    # rel = inv([R(turn) (forward, left)]) = [R(-turn), -R(-turn) (forward, left)]
    rel[..., 0, 0], rel[..., 0, 1] = c, s
    rel[..., 1, 0], rel[..., 1, 1] = -s, c
    rel[..., 0, 3] = -(c * forward + s * left)
    rel[..., 1, 3] = -(-s * forward + c * left)
    rel[..., 2, 2] = rel[..., 3, 3] = 1.0
    return rel


def future_motion(past: np.ndarray, steps: int) -> np.ndarray:
    """The future relative motions ``(steps, 4, 4)`` of one window from its past ones
    ``(P, 4, 4)``, P >= 1 (``rel_motion[:H - 1]``), or a batch ``(B, P, 4, 4)`` ->
    ``(B, steps, 4, 4)``: entry k maps ego frame H - 1 + k to H + k."""
    past = np.asarray(past, dtype=np.float64)
    if past.ndim not in (3, 4) or past.shape[-2:] != (4, 4) or past.shape[-3] < 1:
        raise InputError(
            f"past ego motion must be (P, 4, 4) or (B, P, 4, 4) with P >= 1, got {past.shape}"
        )
    if not np.all(np.isfinite(past)):
        raise InputError("past ego motion: expected finite values, found NaN or inf")
    if not isinstance(steps, Integral) or isinstance(steps, bool) or steps < 1:
        raise InputError(f"steps must be an int >= 1, got {steps!r}")
    moves = ego_steps(past)  # (..., P, 3)
    last = moves[..., -1, :]
    change = last - moves[..., -2, :] if past.shape[-3] > 1 else np.zeros_like(last)
    steps = int(steps)
    ahead = np.arange(1, steps + 1, dtype=np.float64)[:, None]  # (steps, 1)
    coming = last[..., None, :] + ahead * change[..., None, :]  # (..., steps, 3)
    sign = np.where(last[..., None, 0] < 0, -1.0, 1.0)
    stopped = sign * coming[..., 0] <= 0  # (..., steps): the forward distance ran out
    coming[stopped] = 0.0  # a stopped ego stands: no reversing, sliding or turning
    return motions_of_steps(coming)


def step_homographies(
    rel: np.ndarray, grid: Sequence[int], voxel_size: float = VOXEL_SIZE
) -> np.ndarray:
    """Relative motions ``(..., 4, 4)`` -> the grid homographies ``(..., 3, 3)`` of
    :func:`fsfnet.geometry.homography_from_motion` (pixel of frame t to pixel of frame t + 1)."""
    rel = np.asarray(rel, dtype=np.float64)
    flat = [homography_from_motion(r, grid, voxel_size) for r in rel.reshape(-1, 4, 4)]
    return np.array(flat, dtype=np.float64).reshape((*rel.shape[:-2], 3, 3))


def window_homographies(
    past: np.ndarray, steps: int, grid: Sequence[int], voxel_size: float = VOXEL_SIZE
) -> np.ndarray:
    """Step homographies of a batch of windows ``(B, P + steps, 3, 3)`` from the past
    relative motions ``(B, P, 4, 4)``: the P history steps as they were, then the ``steps``
    of :func:`future_motion`; entry i maps frame i to frame i + 1."""
    past = np.asarray(past, dtype=np.float64)
    if past.ndim != 4:
        raise InputError(f"past ego motion must be (B, P, 4, 4) here, got {past.shape}")
    coming = future_motion(past, steps)
    return step_homographies(np.concatenate([past, coming], axis=1), grid, voxel_size)


def past_positions(past: np.ndarray) -> np.ndarray:
    """The history's ego positions float32 ``(B, P + 1, 2)`` in the last frame's ego frame
    (a sample's ``history_traj``) from its past relative motions ``(B, P, 4, 4)``: the origin
    of ego frame t carried by ``rel[P - 1] @ ... @ rel[t]``; the last row is 0."""
    past = np.asarray(past, dtype=np.float64)
    if past.ndim != 4 or past.shape[-2:] != (4, 4):
        raise InputError(f"past ego motion must be (B, P, 4, 4) here, got {past.shape}")
    b, p = past.shape[:2]
    out = np.zeros((b, p + 1, 2), dtype=np.float32)
    chain = np.tile(np.eye(4), (b, 1, 1))  # ego frame t -> ego frame P
    for t in range(p - 1, -1, -1):
        chain = chain @ past[:, t]
        out[:, t] = chain[:, :2, 3]
    return out
