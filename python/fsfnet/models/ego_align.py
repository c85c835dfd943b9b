"""Ego-aligned histories: every history frame seen from each future frame's ego position.

VQ-Mamba predicts the codes of a future frame, which lives in its own ego coordinates
(Occ3D stores each frame around its ego). With the ego moving at 10 m/s a 0.5 s step shifts
the whole scene by about 12 voxels, three 4-voxel tokens, so a predictor that sees the raw
history codes has to learn the ego motion before it can learn anything else; measured on
the demo it stays at chance (code accuracy 0.02 over 512 codes).

Here the motion is taken out with the same estimate the BEV flow uses, which needs nothing
but the history: ``H_j`` is the homography between the height maps of history frames
``j - 1`` and ``j`` (:func:`fsfnet.bevflow.estimate_homography`), so frame ``j`` maps into
the last history frame ``T`` by ``H_T ... H_{j+1}`` and, extrapolating the last pair's
motion, into future frame ``T + k`` by ``H_T^k`` after that. Each history frame is warped
there (:func:`fsfnet.bevflow.warp`) and marked with the columns the warp covers. Columns the
warp brings in from outside the grid, which nothing in the history has seen, keep what the
frame itself shows at that cell (``band="copy"``: Copy-Paste's guess; free would say
"nothing there", which is rarely true of the road ahead) or take the static voxels of the
edge column nearest to where they came from (``band="extend"``: the scene goes on, as the
BEV flow's ``edge="extend"`` has it). So the last frame seen from future frame ``k`` is the
BEV-flow forecast of step ``k`` wherever that forecast knows something, and the guess
elsewhere; what is left for the predictor to learn is what that gets wrong: the cells that
enter the grid, objects that move on their own, and the drift of an extrapolated turn.

Where the window's past ego poses are known (the model's ``data.past_poses``), the chain is
built from them instead and the future steps extrapolate them at constant acceleration
(:mod:`fsfnet.ego_motion`), the ego motion the BEV-flow input then uses too.

Dimension letters: ``b`` batch, ``f`` future frames, ``t`` history frames, ``x y z`` grid.
"""

from __future__ import annotations

import numpy as np

from fsfnet import bevflow
from fsfnet.labels import FREE

ALIGNED_BANDS = ("copy", "extend")  # what the columns from outside the grid hold


def history_homographies(history: np.ndarray) -> np.ndarray:
    """Pair homographies of one history ``(t, x, y, z)`` uint8: ``(t, 3, 3)`` float64, entry
    ``j >= 1`` maps frame ``j - 1`` to frame ``j`` (entry 0 is the identity)."""
    heights = bevflow.height_map(history)  # (t, x, y)
    pairs = [np.eye(3)]
    for j in range(1, history.shape[0]):
        homography, _ = bevflow.estimate_homography(heights[j - 1], heights[j])
        pairs.append(np.asarray(homography, dtype=np.float64))
    return np.stack(pairs)


def alignment_homographies(
    history: np.ndarray, steps: int, motion: np.ndarray | None = None
) -> np.ndarray:
    """``(steps, t, 3, 3)``: entry ``[k - 1, j]`` maps history frame ``j`` of one history
    ``(t, x, y, z)`` into future frame ``t - 1 + k`` (pixels, the engine's convention).

    ``motion`` ``(t - 1 + steps, 3, 3)``, entry i mapping frame i to frame i + 1, is the
    window's ego motion when it is known (:func:`fsfnet.ego_motion.window_homographies`);
    None estimates it from the frames and repeats the last pair's."""
    frames = history.shape[0]
    if motion is None:
        pairs = history_homographies(history)
        last_pair = pairs[-1] if frames > 1 else np.eye(3)
        coming = [last_pair] * steps
    else:
        if motion.shape != (frames - 1 + steps, 3, 3):
            raise ValueError(f"motion must be ({frames - 1 + steps}, 3, 3), got {motion.shape}")
        pairs = np.concatenate([np.eye(3)[None], motion[: frames - 1]])
        coming = list(motion[frames - 1 :])
    to_last = [np.eye(3)] * frames  # frame j -> frame t - 1
    for j in range(frames - 2, -1, -1):
        to_last[j] = to_last[j + 1] @ pairs[j + 1]
    out = np.empty((steps, frames, 3, 3))
    ahead = np.eye(3)
    for k in range(steps):
        ahead = coming[k] @ ahead  # frame t - 1 -> frame t - 1 + k + 1
        for j in range(frames):
            out[k, j] = ahead @ to_last[j]
    return out / out[..., 2:3, 2:3]


def align_history(
    history: np.ndarray, steps: int, motion: np.ndarray | None = None, band: str = "copy"
) -> tuple[np.ndarray, np.ndarray]:
    """Histories ``(b, t, x, y, z)`` uint8 seen from each future frame; ``motion``, the
    windows' known ego motion ``(b, t - 1 + steps, 3, 3)`` or None, as in
    :func:`alignment_homographies`.

    Returns ``(frames, covered)``: ``frames`` uint8 ``(b, steps, t, x, y, z)``, history frame
    ``j`` warped into future frame ``k``; ``covered`` bool ``(b, steps, t, x, y)``, the
    columns of that warp that came from inside the grid. The others hold frame ``j``'s own
    column at that cell (``band="copy"``) or the static voxels of the edge column nearest to
    where they came from (``band="extend"``, :func:`fsfnet.bevflow.warp`'s ``edge``).
    """
    if band not in ALIGNED_BANDS:
        raise ValueError(f"band must be one of {ALIGNED_BANDS}, got {band!r}")
    b, t, x, y, _ = history.shape
    if motion is not None and motion.shape[0] != b:
        raise ValueError(f"motion holds {motion.shape[0]} windows for {b} histories")
    frames = np.empty((b, steps, *history.shape[1:]), dtype=np.uint8)
    covered = np.empty((b, steps, t, x, y), dtype=bool)
    inside = np.zeros((x, y, 1), dtype=np.uint8)  # any label but free
    for i in range(b):
        maps = alignment_homographies(history[i], steps, None if motion is None else motion[i])
        for k in range(steps):
            for j in range(t):
                seen = bevflow.warp(inside, maps[k, j])[..., 0] != FREE
                if band == "extend":
                    frames[i, k, j] = bevflow.warp(history[i, j], maps[k, j], edge="extend")
                else:
                    warped = bevflow.warp(history[i, j], maps[k, j])
                    frames[i, k, j] = np.where(seen[..., None], warped, history[i, j])
                covered[i, k, j] = seen
    return frames, covered
