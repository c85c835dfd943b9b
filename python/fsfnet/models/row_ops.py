"""Softmax and arg-max over the last axis of class scores ``(..., C)``, by the engine
(``_bevflow.softmax_rows`` / ``argmax_rows``) for float32 CPU tensors that need no
gradient, by torch otherwise (CUDA, autograd, half precision). Channels-last class scores
of the occupancy grid have C = 18, a reduction torch's CPU kernels run well below memory
speed (measured on 9.4 M scores: softmax 32 ms in torch, about a third of that in the
engine)."""

from __future__ import annotations

import torch
from torch import Tensor

from fsfnet import _bevflow


def _by_engine(scores: Tensor) -> bool:
    needs_grad = scores.requires_grad and torch.is_grad_enabled()
    return (
        scores.device.type == "cpu"
        and scores.dtype == torch.float32
        and scores.ndim >= 1
        and scores.numel() > 0
        and not needs_grad
    )


def softmax_last(scores: Tensor) -> Tensor:
    """``torch.softmax(scores, dim=-1)``."""
    if not _by_engine(scores):
        return torch.softmax(scores, dim=-1)
    array = scores.detach().contiguous().numpy()
    return torch.from_numpy(_bevflow.softmax_rows(array, threads=torch.get_num_threads()))


def argmax_last(scores: Tensor) -> Tensor:
    """``scores.argmax(dim=-1)`` (int64; the first of equal maxima)."""
    if not _by_engine(scores.detach()):
        return scores.argmax(dim=-1)
    array = scores.detach().contiguous().numpy()
    return torch.from_numpy(_bevflow.argmax_rows(array, threads=torch.get_num_threads()))


def argmax_along(scores: Tensor, dim: int) -> Tensor:
    """``scores.argmax(dim)``, by :func:`argmax_last` with ``dim`` moved last: no copy where
    the scores are a permuted view of channels-last ones (the models' logits and
    probabilities ``(..., 18, X, Y, Z)`` are), where torch's CPU arg-max reads them strided."""
    return argmax_last(scores.movedim(dim, -1))
