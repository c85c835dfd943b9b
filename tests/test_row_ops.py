"""Softmax and arg-max over the class axis: the engine's against torch's."""

from __future__ import annotations

import pytest
import torch

from fsfnet import _bevflow
from fsfnet.errors import InputError
from fsfnet.models.row_ops import argmax_along, argmax_last, softmax_last


def test_engine_softmax_and_argmax_equal_torch() -> None:
    gen = torch.Generator().manual_seed(0)
    scores = torch.randn(3, 5, 7, 18, generator=gen) * 8
    scores[0, 0, 0, 4:6] = 100.0  # a tie: the first of equal maxima
    probs = softmax_last(scores)
    torch.testing.assert_close(probs, torch.softmax(scores, dim=-1))
    labels = argmax_last(scores)
    assert labels.dtype == torch.int64 and labels.shape == (3, 5, 7)
    assert torch.equal(labels, scores.argmax(dim=-1)) and int(labels[0, 0, 0]) == 4
    view = scores.permute(1, 0, 2, 3)  # not contiguous: copied first
    torch.testing.assert_close(softmax_last(view), torch.softmax(view, dim=-1))
    # the engine's own functions, which these call for float32 CPU scores
    engine = torch.from_numpy(_bevflow.softmax_rows(scores.numpy()))
    torch.testing.assert_close(engine, torch.softmax(scores, dim=-1))
    assert torch.equal(torch.from_numpy(_bevflow.argmax_rows(scores.numpy())), labels)


def test_scores_that_need_a_gradient_take_torchs_path() -> None:
    scores = torch.randn(4, 18, requires_grad=True)
    softmax_last(scores)[:, 0].sum().backward()
    assert scores.grad is not None
    with pytest.raises(InputError, match="scores: expected a float32 array"):
        _bevflow.softmax_rows(scores.detach().double().numpy())


def test_argmax_along_the_class_axis_of_a_channels_last_view_equals_torch() -> None:
    gen = torch.Generator().manual_seed(2)
    channels_last = torch.randn(2, 3, 5, 6, 4, 18, generator=gen)  # (b, t, x, y, z, k)
    channels_last[1, 2, 3, 4, 0, 7:9] = 50.0  # a tie: the first of equal maxima
    logits = channels_last.permute(0, 1, 5, 2, 3, 4)  # (b, t, k, x, y, z), as the models give
    labels = argmax_along(logits, 2)
    assert torch.equal(labels, logits.argmax(dim=2)) and int(labels[1, 2, 3, 4, 0]) == 7
    contiguous = logits.contiguous()  # the classes strided: copied, same answer
    assert torch.equal(argmax_along(contiguous, 2), labels)
    assert torch.equal(argmax_along(contiguous.double(), 2), labels)  # torch's own path
