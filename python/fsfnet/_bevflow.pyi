"""The native BEV-flow engine (Rust, PyO3). Use :mod:`fsfnet.bevflow`, its documented wrapper.

Every function releases the GIL while Rust runs and accepts arrays of any strides (non
C-contiguous input is copied). The engine checks every argument, once: a wrong dtype, shape,
value, or a scalar of the wrong type (a bool is no number) raises
:class:`fsfnet.errors.InputError` naming the argument. Homographies map a pixel ``(u, v, 1)``
= (axis-1 index, axis-0 index) of one frame to the next.
"""

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "FREE",
    "SIMD",
    "argmax_rows",
    "estimate_homography",
    "find_homography",
    "flow",
    "forecast",
    "fusion_backward_voxels",
    "fusion_forward_voxels",
    "height_map",
    "lookup_grad",
    "lovasz_softmax",
    "selective_scan_backward",
    "selective_scan_forward",
    "softmax_cross_entropy",
    "softmax_rows",
    "warp",
]

FREE: int
"""Label of a free voxel (17)."""

SIMD: str
"""Vector instructions in use: ``"avx512"``, ``"avx2"``, ``"baseline"`` or ``"native"``."""

def height_map(vol: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """``(..., X, Y)``: 1 + index of the highest non-free voxel of each column, 0 if empty."""

def warp(vol: NDArray[np.uint8], h: NDArray[np.float64], edge: str = "free") -> NDArray[np.uint8]:
    """Every ``(X, Y, Z)`` frame of ``vol`` warped by ``h`` (nearest column; outside free, or
    with ``edge="extend"`` the nearest edge column's static voxels)."""

def flow(h: NDArray[np.float64], rows: int, cols: int) -> NDArray[np.float32]:
    """``(rows, cols, 2)`` BEV flow ``H p - p``, channels ``(du, dv)``."""

def find_homography(
    src_pts: NDArray[np.float64],
    dst_pts: NDArray[np.float64],
    ransac_threshold: float = 3.0,
    max_iters: int = 2000,
    confidence: float = 0.995,
    seed: int = 0,
    refine: bool = True,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """RANSAC homography of ``(N, 2)`` correspondences and its inlier mask ``(N,)``."""

def estimate_homography(
    h0: NDArray[np.uint8],
    h1: NDArray[np.uint8],
    ransac_threshold: float = 1.0,
    seed: int = 0,
    model: str = "homography",
) -> tuple[NDArray[np.float64], float]:
    """Homography from height map ``h0`` to ``h1`` and its inlier ratio (identity, 0.0 if none)."""

def forecast(
    history: NDArray[np.uint8],
    steps: int = 4,
    motion: str = "last-pair",  # or "constant-velocity", "instances"
    ego_motion: NDArray[np.float64] | None = None,
    ransac_threshold: float = 1.0,
    seed: int = 0,
    threads: int | None = None,
    model: str = "homography",
    edge: str = "free",  # or "extend"
) -> NDArray[np.uint8]:
    """``(steps, X, Y, Z)`` (or ``(B, steps, X, Y, Z)``) forecast of a ``(B?, T, X, Y, Z)`` history.

    ``ego_motion``: ``(steps, 3, 3)`` homographies (for every sequence) or ``(B, steps, 3, 3)``
    (one list per sequence; only with a batch history of the same ``B``), step k mapping frame
    T-1+k-1 to T-1+k; when given, the motion is not estimated.
    """

def selective_scan_forward(
    u: NDArray[np.float32],
    delta: NDArray[np.float32],
    A: NDArray[np.float32],
    B: NDArray[np.float32],
    C: NDArray[np.float32],
    D: NDArray[np.float32] | None = None,
    z: NDArray[np.float32] | None = None,
    delta_bias: NDArray[np.float32] | None = None,
    delta_softplus: bool = False,
    return_last_state: bool = True,
    threads: int | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32] | None]:
    """Fused selective scan, channels last: ``(y, last_state)``.

    ``u``, ``delta``, ``z``: ``(B, L, D)``; ``A``: ``(D, N)``; ``B``, ``C``: ``(B, L, G, N)``;
    ``D``, ``delta_bias``: ``(D,)``. ``y`` is ``(B, L, D)``, the last state ``(B, D, N)``
    (None without ``return_last_state``: not writing it saves a quarter of the work on
    sequences of a few steps).
    """

def selective_scan_backward(
    u: NDArray[np.float32],
    delta: NDArray[np.float32],
    A: NDArray[np.float32],
    B: NDArray[np.float32],
    C: NDArray[np.float32],
    grad_y: NDArray[np.float32],
    D: NDArray[np.float32] | None = None,
    z: NDArray[np.float32] | None = None,
    delta_bias: NDArray[np.float32] | None = None,
    delta_softplus: bool = False,
    grad_last: NDArray[np.float32] | None = None,
    threads: int | None = None,
) -> tuple[
    tuple[
        NDArray[np.float32],
        NDArray[np.float32],
        NDArray[np.float32],
        NDArray[np.float32],
        NDArray[np.float32],
    ],
    tuple[NDArray[np.float32] | None, NDArray[np.float32] | None, NDArray[np.float32] | None],
]:
    """Gradients ``(u, delta, A, B, C)`` and ``(D, z, delta_bias)`` (None where not given) of
    :func:`selective_scan_forward`, given those of ``y`` and of the last state."""

def softmax_cross_entropy(
    scores: NDArray[np.float32],
    labels: NDArray[np.int64],
    weight: NDArray[np.float32] | None = None,
    threads: int | None = None,
) -> tuple[float, NDArray[np.float32]]:
    """Fused softmax cross-entropy: ``(loss, grad)``.

    ``scores``: ``(M, C)``; ``labels``: ``(M,)``, each in ``0..C``; ``weight``: ``(C,)``.
    ``loss`` is the weighted mean over the rows (``torch.nn.functional.cross_entropy``), and
    ``grad`` ``(M, C)`` its gradient in the scores.
    """

def lovasz_softmax(
    probs: NDArray[np.float32],
    labels: NDArray[np.int64],
    all_classes: bool = False,
    threads: int | None = None,
) -> tuple[float, NDArray[np.float32]]:
    """Lovasz-softmax: ``(loss, grad)``.

    ``probs``: ``(M, C)`` class probabilities; ``labels``: ``(M,)``, each in ``0..C``.
    ``loss`` is the mean over the classes present in ``labels`` (``all_classes``: over every
    class) of the Lovasz extension of the Jaccard loss, 0 with no class to average; ``grad``
    ``(M, C)`` its gradient in the probabilities.
    """

def lookup_grad(
    indices: NDArray[np.int64],
    grad: NDArray[np.float32],
    rows: int,
    threads: int | None = None,
) -> NDArray[np.float32]:
    """Gradient ``(rows, W)`` of the table of the lookup ``out = table[indices]``, given
    ``grad = d out`` of shape ``indices.shape + (W,)``: the gradient rows summed per index.
    Every index must lie in ``0..rows``.
    """

def softmax_rows(scores: NDArray[np.float32], threads: int | None = None) -> NDArray[np.float32]:
    """The softmax over the last axis of ``scores`` ``(..., C)``."""

def argmax_rows(scores: NDArray[np.float32], threads: int | None = None) -> NDArray[np.int64]:
    """``(...)``: the index of the largest score over the last axis of ``scores`` ``(..., C)``
    (the first of equal ones; a NaN counts as the largest, as in torch)."""

def fusion_forward_voxels(
    probs: NDArray[np.float32],
    bev: NDArray[np.int64],
    vq: NDArray[np.int64],
    horizon: NDArray[np.int64],
    trust: NDArray[np.float32],
    gate_table: NDArray[np.float32],
    alpha: NDArray[np.float32],
    pair: NDArray[np.float32],
    embed: NDArray[np.float32],
    gate_init: float,
    threads: int | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """Quality Fusion's coarse fusion of every voxel: ``(fused, embedding, gates)``.

    ``probs``: ``(N, P, Z, C)`` VQ-Mamba's class probabilities of N maps of P columns;
    ``bev``, ``vq``: ``(N, P, Z)`` the two labels; ``horizon``: ``(N,)`` each map's future
    frame; ``trust``: ``(N, P, Q)`` trust maps per column (Q may be 0); ``gate_table``:
    ``(F, Z, C, C, 2, 3 + Q)`` the weights of the gate features ``[1, p(vq), p(bev), q]`` of
    either gate by (frame, height, BEV label, VQ label); ``alpha``: ``(N, C)`` class weights;
    ``pair``: ``(C, C, D)`` embeddings by label pair; ``embed``: ``(C, D)``. ``fused`` and
    ``gates`` are ``(N, P, Z, 2)`` (at the BEV label, at the VQ label), ``embedding``
    ``(N, P, Z, D)`` = ``pair[b, v] + embed[b] fused_b + embed[v] fused_v``.
    """

def fusion_backward_voxels(
    probs: NDArray[np.float32],
    bev: NDArray[np.int64],
    vq: NDArray[np.int64],
    horizon: NDArray[np.int64],
    trust: NDArray[np.float32],
    gate_table: NDArray[np.float32],
    alpha: NDArray[np.float32],
    pair: NDArray[np.float32],
    embed: NDArray[np.float32],
    gate_init: float,
    gates: NDArray[np.float32],
    grad_fused: NDArray[np.float32],
    grad_embedding: NDArray[np.float32],
    threads: int | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """Gradients ``(gate_table, alpha, pair, embed)`` of :func:`fusion_forward_voxels`, given
    those of ``fused`` and ``embedding`` and the ``gates`` it returned."""
