"""The selective scan fused in the Rust engine (``scan.rs``), on CPU tensors, as an autograd
function: one pass per sequence with the states in registers, no ``(b, d, n, l)`` tensors.

Dimension letters as in :mod:`fsfnet.models.scan`; ``g`` groups of ``B`` and ``C``.

The engine computes, channels last (``(b, l, d)``, as a Mamba block holds its activations,
so views of them pass without a copy), ``y[b, t, d] = (sum_n C[b, t, g, n] x[t, d, n] +
D[d] u[b, t, d]) * silu(z[b, t, d])`` with ``x[t, d] = exp(dt[t, d] A[d]) x[t - 1, d] +
dt[t, d] u[b, t, d] B[b, t, g]`` and ``dt = softplus(delta + delta_bias)``, and every
gradient. The backward recomputes the states rather than keeping them, as the CUDA kernel of
``mamba_ssm`` does.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from fsfnet import _bevflow


def fused_scan(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None,
    z: Tensor | None,
    delta_bias: Tensor | None,
    delta_softplus: bool,
    return_last_state: bool = True,
) -> tuple[Tensor, Tensor | None]:
    """``(y, last_state)`` of float32 CPU tensors: ``u``, ``delta``, ``z`` ``(b, l, d)``,
    ``A`` ``(d, n)``, ``B``, ``C`` ``(b, l, g, n)``, ``D``, ``delta_bias`` ``(d,)``; ``y``
    ``(b, l, d)``, the last state ``(b, d, n)`` (None unless ``return_last_state``: the
    engine then does not write it)."""
    y, last = _FusedScan.apply(
        u, delta, A, B, C, D, z, delta_bias, delta_softplus, return_last_state
    )
    return y, last


def group_major(BC: Tensor, dim: int, batch: int, length: int) -> Tensor:
    """``B`` or ``C`` of any form of :func:`~fsfnet.models.scan.selective_scan` as the
    engine's float32 ``(b, l, g, n)``: ``(d, n)`` fixed becomes ``g = d`` groups."""
    BC = BC.float()
    if BC.ndim == 2:  # (d, n): the same at every step and for every batch element
        return BC[None, None].expand(batch, length, dim, -1)
    if BC.ndim == 3:  # (b, n, l): one group
        return BC.transpose(1, 2).unsqueeze(2)
    return BC.permute(0, 3, 1, 2)  # (b, g, n, l) -> (b, l, g, n)


def _array(t: Tensor) -> np.ndarray:
    return t.detach().float().contiguous().numpy()


def _optional(t: Tensor | None) -> np.ndarray | None:
    return None if t is None else _array(t)


class _FusedScan(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any,
        u: Tensor,
        delta: Tensor,
        A: Tensor,
        B: Tensor,
        C: Tensor,
        D: Tensor | None,
        z: Tensor | None,
        delta_bias: Tensor | None,
        delta_softplus: bool,
        return_last_state: bool,
    ) -> tuple[Tensor, Tensor | None]:
        y, last = _bevflow.selective_scan_forward(
            _array(u),
            _array(delta),
            _array(A),
            _array(B),
            _array(C),
            D=_optional(D),
            z=_optional(z),
            delta_bias=_optional(delta_bias),
            delta_softplus=delta_softplus,
            return_last_state=return_last_state,
            threads=torch.get_num_threads(),
        )
        ctx.save_for_backward(u, delta, A, B, C, D, z, delta_bias)
        ctx.delta_softplus = delta_softplus
        ctx.set_materialize_grads(False)
        return torch.from_numpy(y), None if last is None else torch.from_numpy(last)

    @staticmethod
    def backward(ctx: Any, grad_y: Tensor | None, grad_last: Tensor | None) -> tuple[Any, ...]:
        u, delta, A, B, C, D, z, delta_bias = ctx.saved_tensors
        if grad_y is None:
            grad_y = torch.zeros_like(u)
        required, optional = _bevflow.selective_scan_backward(
            _array(u),
            _array(delta),
            _array(A),
            _array(B),
            _array(C),
            _array(grad_y),
            D=_optional(D),
            z=_optional(z),
            delta_bias=_optional(delta_bias),
            delta_softplus=ctx.delta_softplus,
            grad_last=_optional(grad_last),
            threads=torch.get_num_threads(),
        )
        grads: list[Tensor | None] = [torch.from_numpy(g) for g in required]
        grads += [None if g is None else torch.from_numpy(g) for g in optional]
        return (*grads, None, None)
