"""Segmentation losses: Lovasz-softmax (Berman et al., CVPR 2018) and a fused cross-entropy.

Inputs follow ``torch.nn.functional.cross_entropy``: scores ``(b, k, ...)`` with the classes
on dim 1 and labels ``(b, ...)`` int64. ``ignore`` (a label value) and ``mask`` (bool, like
the labels, True = counted) drop voxels from a loss. :func:`cross_entropy` takes score rows
``(m, k)``, as channels-last logits hold them.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

from fsfnet import _bevflow
from fsfnet.errors import InputError


def cross_entropy(
    rows: Tensor, labels: Tensor, weight: Tensor | None = None, pick: Tensor | None = None
) -> tuple[Tensor, Tensor | None]:
    """``F.cross_entropy(rows, labels, weight)`` of score rows ``(m, k)`` and labels ``(m,)``,
    and with ``pick`` (indices ``(n,)``) the rows ``rows[pick]``, for a second loss on a
    sample of them (the Lovasz term); None without.

    On a CPU, float32 rows that need a gradient take the engine's fused softmax
    cross-entropy (``_bevflow.softmax_cross_entropy``): its one pass over the rows writes the
    loss and its gradient, and the backward scales that gradient and adds the sample's into it
    in place, where autograd would run a log-softmax backward and add a zero-filled ``(m, k)``
    tensor for the sample (3-4 passes over the rows). Elsewhere torch's own: other devices and
    dtypes, labels other than int64, a ``weight`` that needs a gradient. The fused path takes
    labels that are classes only (no ``ignore_index``: it raises ``InputError``), and its
    backward runs once (``retain_graph`` is refused) and is not differentiable again.
    """
    fused = (
        rows.device.type == "cpu"
        and rows.dtype == torch.float32
        and rows.requires_grad
        and torch.is_grad_enabled()
        and labels.dtype == torch.int64
        and (weight is None or not weight.requires_grad)
    )
    if not fused:
        return F.cross_entropy(rows, labels, weight=weight), None if pick is None else rows[pick]
    loss, sample = _FusedCrossEntropy.apply(rows, labels, weight, pick)
    return loss, sample


class _FusedCrossEntropy(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any, rows: Tensor, labels: Tensor, weight: Tensor | None, pick: Tensor | None
    ) -> tuple[Tensor, Tensor | None]:
        loss, grad = _bevflow.softmax_cross_entropy(
            rows.detach().numpy(),
            labels.detach().contiguous().numpy(),
            weight=None if weight is None else weight.detach().float().contiguous().numpy(),
            threads=torch.get_num_threads(),
        )
        ctx.grad = torch.from_numpy(grad)  # (m, k): consumed by the one backward
        ctx.pick = pick
        ctx.set_materialize_grads(False)
        sample = None if pick is None else rows.detach()[pick]
        return torch.tensor(loss, dtype=rows.dtype), sample

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad_loss: Tensor | None, grad_sample: Tensor | None) -> tuple[Any, ...]:
        grad = ctx.grad
        if grad is None:
            raise RuntimeError(
                "fsfnet.losses.cross_entropy: the fused cross-entropy's backward ran twice "
                "(retain_graph): it consumes its saved gradient"
            )
        ctx.grad = None
        if grad_loss is None:
            grad.zero_()
        else:
            grad.mul_(grad_loss)
        if grad_sample is not None:
            grad.index_add_(0, ctx.pick, grad_sample)
        return grad, None, None, None


def sample_rows(total: int, count: int, device: torch.device) -> Tensor:
    """``count`` distinct indices of ``0..total`` drawn uniformly, int64 on ``device``, from a
    seed drawn from torch's global generator (so ``torch.manual_seed`` fixes them): numpy's
    sampler without replacement costs about ``count`` steps, where ``torch.randperm(total)``
    permutes all ``total`` (15.8 against 1.2 ms for 32 768 of 524 288 on one thread)."""
    seed = int(torch.randint(2**62, (1,)))
    rows = np.random.default_rng(seed).choice(total, size=count, replace=False)
    return torch.from_numpy(rows.astype(np.int64)).to(device)


def lovasz_grad(gt_sorted: Tensor) -> Tensor:
    """Gradient of the Lovasz extension of the Jaccard loss at errors sorted descending.

    ``gt_sorted`` (m,) is 1 where the sorted voxel belongs to the class. Entry ``i`` is
    ``J(i) - J(i - 1)`` where ``J(i)`` is the Jaccard loss when the ``i + 1`` largest errors
    are the mispredicted set.
    """
    gts = gt_sorted.sum()
    intersection = gts - gt_sorted.cumsum(0)
    union = gts + (1.0 - gt_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    if gt_sorted.numel() > 1:
        jaccard = torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]])
    return jaccard


def lovasz_softmax_flat(probs: Tensor, labels: Tensor, classes: str = "present") -> Tensor:
    """Lovasz-softmax on ``probs (m, k)`` (rows sum to 1) and ``labels (m,)``.

    ``classes="present"`` averages over the classes that occur in ``labels`` (the paper's
    choice); ``"all"`` over every class (an absent class contributes its largest
    probability: the Lovasz extension at a set with no ground truth).

    On a CPU, float32 probabilities with int64 labels take the engine
    (``_bevflow.lovasz_softmax``: each class's errors sorted by three counting passes, the
    loss and its gradient in one call, where torch runs a comparison sort per class and
    autograd the cumulative sums back; 3.5x faster on the tokenizer's 16 384 x 18 rows, their
    softmax included); elsewhere torch's own (:func:`lovasz_softmax_torch`).
    """
    if classes not in ("present", "all"):
        raise InputError(f"classes must be 'present' or 'all', got {classes!r}")
    engine = (
        probs.device.type == "cpu"
        and probs.dtype == torch.float32
        and probs.ndim == 2
        and labels.device.type == "cpu"
        and labels.dtype == torch.int64
    )
    if not engine:
        return lovasz_softmax_torch(probs, labels, classes)
    loss: Tensor = _EngineLovasz.apply(probs, labels, classes == "all")
    return loss


class _EngineLovasz(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, probs: Tensor, labels: Tensor, all_classes: bool) -> Tensor:
        loss, grad = _bevflow.lovasz_softmax(
            probs.detach().contiguous().numpy(),
            labels.detach().contiguous().numpy(),
            all_classes=all_classes,
            threads=torch.get_num_threads(),
        )
        ctx.save_for_backward(torch.from_numpy(grad))  # (m, k)
        return torch.tensor(loss, dtype=probs.dtype)

    @staticmethod
    def backward(ctx: Any, grad_loss: Tensor) -> tuple[Any, ...]:
        (grad,) = ctx.saved_tensors
        return grad * grad_loss, None, None


def lovasz_softmax_torch(probs: Tensor, labels: Tensor, classes: str = "present") -> Tensor:
    """:func:`lovasz_softmax_flat` in torch operations, on any device (differentiable
    twice)."""
    if classes not in ("present", "all"):
        raise InputError(f"classes must be 'present' or 'all', got {classes!r}")
    if probs.numel() == 0:
        return probs.sum() * 0.0
    num_classes = probs.shape[1]
    terms = []
    for c in range(num_classes):
        fg = (labels == c).to(probs.dtype)
        if classes == "present" and fg.sum() == 0:
            continue
        errors = (fg - probs[:, c]).abs()
        errors_sorted, order = torch.sort(errors, descending=True)
        terms.append(torch.dot(errors_sorted, lovasz_grad(fg[order])))
    if not terms:
        return probs.sum() * 0.0
    return torch.stack(terms).mean()


def lovasz_softmax(
    probs: Tensor,
    labels: Tensor,
    classes: str = "present",
    ignore: int | None = None,
    mask: Tensor | None = None,
    max_voxels: int | None = None,
    from_logits: bool = False,
) -> Tensor:
    """Lovasz-softmax loss of class probabilities ``probs (b, k, ...)`` against ``labels``.

    ``max_voxels`` evaluates the loss on that many voxels drawn uniformly at random (torch's
    global generator; a cheaper estimate for large 3D grids, where sorting is the cost);
    ``None`` uses them all. ``from_logits`` applies the softmax (after the draw) itself.
    """
    flat_probs, flat_labels = _flatten(probs, labels, ignore, mask)
    if max_voxels is not None and flat_labels.numel() > max_voxels:
        rows = sample_rows(flat_labels.numel(), max_voxels, flat_labels.device)
        flat_probs, flat_labels = flat_probs[rows], flat_labels[rows]
    if from_logits:
        flat_probs = flat_probs.float().softmax(1)
    return lovasz_softmax_flat(flat_probs, flat_labels, classes)


def _flatten(
    scores: Tensor, labels: Tensor, ignore: int | None, mask: Tensor | None
) -> tuple[Tensor, Tensor]:
    """``(b, k, ...)`` and ``(b, ...)`` -> kept rows ``(m, k)`` and ``(m,)``."""
    if (
        scores.ndim < 2
        or scores.shape[0] != labels.shape[0]
        or scores.shape[2:] != labels.shape[1:]
    ):
        raise InputError(
            f"scores must be (b, k, ...) matching labels (b, ...), got {tuple(scores.shape)} "
            f"and {tuple(labels.shape)}"
        )
    if labels.dtype != torch.int64:
        raise InputError(f"labels must be int64, got {labels.dtype}")
    num_classes = scores.shape[1]
    flat_scores = scores.movedim(1, -1).reshape(-1, num_classes)
    flat_labels = labels.reshape(-1)
    keep = torch.ones_like(flat_labels, dtype=torch.bool)
    if mask is not None:
        if mask.shape != labels.shape:
            raise InputError(f"mask must have the labels' shape {tuple(labels.shape)}")
        keep &= mask.reshape(-1).bool()
    if ignore is not None:
        keep &= flat_labels != ignore
    if bool(keep.all()):
        return flat_scores, flat_labels
    return flat_scores[keep], flat_labels[keep]
