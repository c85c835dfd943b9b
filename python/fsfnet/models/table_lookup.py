"""Table lookups (``F.embedding``) whose gradient, on a CPU, is one engine pass.

Torch's CPU backward of an embedding sorts the indices before it sums the gradient rows of
each; the tokenizer looks up its 18-row class table once per voxel (163 840 indices a step
at the demo's shapes), and that sort cost more than the step's convolutions' backward (28 ms
of a 290 ms step, measured with ``torch.profiler``). ``_bevflow.lookup_grad`` adds every row
into its table row in one pass instead.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

from fsfnet import _bevflow


def lookup(indices: Tensor, table: Tensor) -> Tensor:
    """``F.embedding(indices, table)``: rows of ``table (k, w)`` at int64 ``indices (...)``,
    ``(..., w)``. A float32 CPU table that needs a gradient gets it from the engine; anything
    else (CUDA, other dtypes, no gradient) is torch's own."""
    engine = (
        table.device.type == "cpu"
        and table.dtype == torch.float32
        and table.ndim == 2
        and indices.dtype == torch.int64
        and table.requires_grad
        and torch.is_grad_enabled()
    )
    if not engine:
        return F.embedding(indices, table)
    return _Lookup.apply(indices, table)


class _Lookup(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, indices: Tensor, table: Tensor) -> Tensor:
        indices = indices.contiguous()  # once: the lookup and the backward read the same copy
        ctx.save_for_backward(indices)
        ctx.rows = table.shape[0]
        return F.embedding(indices, table)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[None, Tensor]:
        (indices,) = ctx.saved_tensors
        table = _bevflow.lookup_grad(
            indices.numpy(),
            grad.float().contiguous().numpy(),
            ctx.rows,
            threads=torch.get_num_threads(),
        )
        return None, torch.from_numpy(table)
