"""Coarse BEV-flow forecasting (FSF-Net, Appendix A), backed by the Rust engine.

A frame is a uint8 label volume ``(X, Y, Z)`` (label 17 = free). A homography is a float64
``(3, 3)`` array with ``H[2, 2] == 1`` mapping a pixel ``(u, v, 1)`` of frame t-1 to frame t,
where ``u`` is the axis-1 index and ``v`` the axis-0 index (OpenCV's ``(x, y)`` for an image
whose rows are axis 0), so results compare directly with ``cv2.findHomography`` and
``cv2.warpPerspective``.

Every function releases the GIL while Rust runs; bad input raises
:class:`fsfnet.errors.InputError` (a ``ValueError``) naming the argument. The engine's loops
run with the widest vector instructions of the CPU (:data:`SIMD`); the environment variable
``FSFNET_SIMD=baseline|avx2|avx512``, read at import, caps them. Every level gives the same
results.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from fsfnet import _bevflow
from fsfnet.arrays import host
from fsfnet.errors import InputError
from fsfnet.geometry import homography_from_motion
from fsfnet.labels import VOXEL_SIZE

__all__ = [
    "FREE",
    "SIMD",
    "estimate_homography",
    "find_homography",
    "flow",
    "forecast",
    "height_map",
    "warp",
]

FREE: int = _bevflow.FREE
SIMD: str = _bevflow.SIMD
"""Vector instructions the engine uses: ``"avx512"``, ``"avx2"``, ``"baseline"`` (SSE2) on
x86-64, ``"native"`` elsewhere."""

_cap = os.environ.get("FSFNET_SIMD", "").strip()
if _cap and _cap.lower() not in ("baseline", "avx2", "avx512"):
    warnings.warn(
        f"FSFNET_SIMD={_cap!r} is none of baseline, avx2, avx512 and is ignored: "
        f"the engine uses {SIMD}",
        stacklevel=1,
    )

Motion = Literal["last-pair", "constant-velocity", "instances"]
Model = Literal["homography", "rigid"]
Edge = Literal["free", "extend"]


def _array(value: ArrayLike) -> np.ndarray:
    """``value`` as a numpy array, its dtype kept (the engine checks it)."""
    return np.asarray(host(value))


def _float64(value: ArrayLike, name: str, form: str) -> np.ndarray:
    """``value`` as a C-contiguous float64 array (any real dtype converts)."""
    try:
        array = np.asarray(host(value))
    except (TypeError, ValueError) as error:
        raise InputError(f"{name}: expected {form}, got {type(value).__name__}") from error
    if array.dtype.kind not in "fiu":
        raise InputError(f"{name}: expected {form} of real numbers, got dtype {array.dtype}")
    return np.ascontiguousarray(array, dtype=np.float64)


def _positive(value: object, name: str) -> float:
    """``value`` as a finite float > 0: for ``voxel_size``, which the engine never sees."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise InputError(f"{name}: expected a number > 0, got {value!r}")
    number = float(value)
    if not (np.isfinite(number) and number > 0):
        raise InputError(f"{name}: expected a finite number > 0, got {value}")
    return number


def height_map(vol: ArrayLike) -> np.ndarray:
    """Height map of label volumes.

    Args:
        vol: uint8 labels ``(..., X, Y, Z)``, values 0..17.

    Returns:
        uint8 ``(..., X, Y)``: 1 + index of the highest non-free voxel of each column,
        0 for an empty column.
    """
    return _bevflow.height_map(_array(vol))


def find_homography(
    src_pts: ArrayLike,
    dst_pts: ArrayLike,
    ransac_threshold: float = 3.0,
    max_iters: int = 2000,
    confidence: float = 0.995,
    seed: int = 0,
    refine: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC homography on given correspondences, like ``cv2.findHomography(..., RANSAC)``.

    4-point samples solved by normalised DLT, inlier when the squared reprojection error is
    at most ``ransac_threshold ** 2``, adaptive iteration count, refit on all inliers, then
    Levenberg-Marquardt refinement (``refine``). Deterministic for a ``seed``.

    Args:
        src_pts: ``(N, 2)`` points ``(u, v)``, N >= 4.
        dst_pts: ``(N, 2)`` points, the images of ``src_pts``.

    Returns:
        ``(H, inlier_mask)``: float64 ``(3, 3)`` and bool ``(N,)`` (inliers of the returned
        ``H``). When no sample gives a model (degenerate points) the identity and an all-False
        mask.
    """
    form = "an (N, 2) array of points"
    return _bevflow.find_homography(
        _float64(src_pts, "src_pts", form),
        _float64(dst_pts, "dst_pts", form),
        ransac_threshold=ransac_threshold,
        max_iters=max_iters,
        confidence=confidence,
        seed=seed,
        refine=bool(refine),
    )


def estimate_homography(
    h0: ArrayLike,
    h1: ArrayLike,
    ransac_threshold: float = 1.0,
    seed: int = 0,
    model: Model = "homography",
) -> tuple[np.ndarray, float]:
    """Homography from height map ``h0`` to ``h1`` and its inlier ratio.

    Corners of ``h0`` (Shi-Tomasi, spread over the map; flat ground has none) are tracked
    into ``h1`` by pyramidal Lucas-Kanade with a forward-backward check, then fitted by
    :func:`find_homography`'s RANSAC with ``ransac_threshold`` (cells).

    Args:
        h0, h1: uint8 height maps ``(X, Y)`` of the same shape (see :func:`height_map`).
        model: ``"homography"`` (default, the paper): the general homography, RANSAC +
            refit + Levenberg-Marquardt on the inliers, then refined by direct alignment of
            the two height images (inverse compositional Gauss-Newton over every textured
            cell, Huber-weighted against moving objects), which pins down the 8 entries far
            better than a few quantised corners; or ``"rigid"``: the rotation + translation
            closest to the RANSAC inliers after a second, guided tracking pass (the exact
            model of ego motion on a BEV grid).

    Returns:
        ``(H, inlier_ratio)``; the identity and 0.0 when the maps carry too little structure
        or the fit is not a plausible ego motion (never a wild matrix).
    """
    return _bevflow.estimate_homography(
        _array(h0), _array(h1), ransac_threshold=ransac_threshold, seed=seed, model=model
    )


def flow(H: ArrayLike, shape: Sequence[int]) -> np.ndarray:
    """BEV scene flow ``H p - p`` (paper Eq. 3) on a grid.

    Args:
        H: float64 ``(3, 3)`` invertible homography (a singular one raises, as in :func:`warp`).
        shape: the grid, ``(X, Y)`` or ``(X, Y, Z)``.

    Returns:
        float32 ``(X, Y, 2)``: ``flow[i, j] = (u' - u, v' - v)`` for the pixel
        ``(u, v) = (j, i)``, i.e. channel 0 along axis 1 and channel 1 along axis 0.
    """
    if not isinstance(shape, Sequence) or len(shape) not in (2, 3):
        raise InputError(f"shape: expected (X, Y) or (X, Y, Z), got {shape!r}")
    return _bevflow.flow(_float64(H, "H", "a (3, 3) homography"), shape[0], shape[1])


def warp(vol: ArrayLike, H: ArrayLike, edge: Edge = "free") -> np.ndarray:
    """Nearest-neighbour column warp of label volumes.

    Each output column ``p`` takes the source column nearest to ``H^-1 p``; columns from
    outside the grid become free (17). Equals ``cv2.warpPerspective(slice, H, (Y, X),
    flags=INTER_NEAREST, borderValue=17)`` applied to every ``z`` slice.

    Args:
        vol: uint8 labels ``(..., X, Y, Z)``; every frame is warped by the same ``H``.
        H: float64 ``(3, 3)`` invertible homography.
        edge: ``"extend"`` fills the columns from outside as :func:`forecast` does (the
            nearest edge column's voxels, ``cv2.BORDER_REPLICATE``, those of movable classes
            free) instead of leaving them free.
    """
    return _bevflow.warp(_array(vol), _float64(H, "H", "a (3, 3) homography"), edge=edge)


def _ego_homographies(
    ego_motion: ArrayLike, history_shape: tuple[int, ...], voxel_size: float
) -> np.ndarray:
    """The engine's ``(steps, 3, 3)`` or ``(B, steps, 3, 3)`` homographies: 4x4 relative ego
    motions are turned into grid homographies, anything else passes as given (the engine
    checks the shape, the steps, the batch axis and the values)."""
    form = "(steps, 3, 3) homographies or (steps, 4, 4) ego motions, optionally with a batch axis"
    motions = _float64(ego_motion, "ego_motion", form)
    if motions.ndim not in (3, 4) or motions.shape[-2:] != (4, 4) or len(history_shape) < 3:
        return motions
    if not np.all(np.isfinite(motions)):
        raise InputError("ego_motion: expected finite values, found NaN or inf")
    grid = history_shape[-3:-1]
    flat = motions.reshape(-1, 4, 4)
    converted = [homography_from_motion(rel, grid, voxel_size) for rel in flat]
    return np.array(converted, np.float64).reshape((*motions.shape[:-2], 3, 3))


def forecast(
    history: ArrayLike,
    steps: int = 4,
    motion: Motion = "last-pair",
    ego_motion: ArrayLike | None = None,
    *,
    voxel_size: float = VOXEL_SIZE,
    ransac_threshold: float = 1.0,
    seed: int = 0,
    threads: int | None = None,
    model: Model = "homography",
    edge: Edge = "free",
) -> np.ndarray:
    """The coarse BEV-flow forecast: the last history frame warped by ``H^k``, k = 1..steps.

    Args:
        history: uint8 labels ``(T, X, Y, Z)``, or a batch ``(B, T, X, Y, Z)`` forecast in
            parallel; T >= 2 unless ``ego_motion`` is given.
        steps: number of future frames, >= 1.
        motion: ``"last-pair"`` (the paper: ``H`` between the last two frames),
            ``"constant-velocity"`` (the median rigid motion of all consecutive pairs, so one
            bad pair cannot wreck the forecast) or ``"instances"``: the last pair's ``H`` for
            the scene, and every object of a movable class (car, truck, bus, trailer,
            construction vehicle, motorcycle, bicycle, pedestrian) that moved between the
            last two frames carried by its own rigid motion (translation and yaw per frame,
            kept constant) composed with ``H``. Objects are 8-connected components of one
            class in the bird's-eye view, matched after ego compensation within 20 cells per
            frame (8 m at 0.4 m voxels, 16 m/s at 2 Hz: a farther match is not the same
            object), a factor of 2 in size (any, for an object cut by the grid's border,
            whose step is then the best overlap of its outlines rather than its centroid's)
            and the same class; turns are capped at 0.5 rad per frame and at the step over
            12.5 cells (a 5 m turning radius). Objects that match nothing or move less than a
            cell per frame stay with the
            ego motion; the cells a mover leaves take what the previous frame saw there, or
            become free. Needs T >= 2 even with ``ego_motion``.
        ego_motion: known future ego motion used instead of the estimate: ``steps``
            homographies ``(steps, 3, 3)`` (step k maps frame T-1+k-1 to T-1+k, in pixels)
            or ``steps`` relative ego motions ``(steps, 4, 4)``, ``rel = inv(E[t+1]) @ E[t]``;
            a leading batch axis ``B`` gives one list per sequence.
        voxel_size: metres per cell, to turn 4x4 ego motions into homographies.
        ransac_threshold: inlier threshold of the estimate, in cells.
        seed: RANSAC seed (the result is deterministic for a seed).
        threads: rayon threads for the batch (None: all cores, or ``RAYON_NUM_THREADS``); 1
            runs it on the calling thread, as it always runs a single sequence.
        model: the estimated motion model, see :func:`estimate_homography`.
        edge: what the columns entering the grid from outside hold, which no history frame
            saw: ``"free"`` (FSF-Net) or ``"extend"``, the scene going on past the edge: each
            takes the static voxels of the source column nearest to where it came from (the
            source cell clamped to the grid, ``cv2.BORDER_REPLICATE``), the voxels of movable
            classes there free.

    Returns:
        uint8 ``(steps, X, Y, Z)``, or ``(B, steps, X, Y, Z)`` for a batch.
    """
    labels = _array(history)
    homographies = None
    if ego_motion is not None:
        voxel_size = _positive(voxel_size, "voxel_size")
        homographies = _ego_homographies(ego_motion, labels.shape, voxel_size)
    return _bevflow.forecast(
        labels,
        steps=steps,
        motion=motion,
        ego_motion=homographies,
        ransac_threshold=ransac_threshold,
        seed=seed,
        threads=threads,
        model=model,
        edge=edge,
    )
