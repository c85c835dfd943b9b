"""Lovasz-softmax against the Lovasz extension computed from its definition, the engine's
against torch's; the fused cross-entropy against torch's."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fsfnet import _bevflow
from fsfnet.errors import InputError
from fsfnet.losses import (
    cross_entropy,
    lovasz_grad,
    lovasz_softmax,
    lovasz_softmax_flat,
    lovasz_softmax_torch,
    sample_rows,
)


def _extension_by_integral(errors: np.ndarray, fg: np.ndarray) -> float:
    """Lovasz extension of the Jaccard loss: integral over t of J({i: e_i > t})."""
    levels = np.concatenate([[0.0], np.unique(errors)])
    total = 0.0
    for lo, hi in itertools.pairwise(levels):
        wrong = errors > lo  # the set {e > t} for every t in [lo, hi)
        union = np.logical_or(fg, wrong).sum()
        total += (hi - lo) * (wrong.sum() / union if union else 0.0)
    return total


def _reference(probs: np.ndarray, labels: np.ndarray) -> float:
    terms = []
    for c in range(probs.shape[1]):
        fg = labels == c
        if fg.any():
            terms.append(_extension_by_integral(np.abs(fg - probs[:, c]), fg))
    return float(np.mean(terms))


def test_lovasz_grad_by_hand() -> None:
    # sorted gt [1, 0, 1]: J = 1 - (2 - cumsum) / (2 + cumsum(1 - gt)) = [1/2, 2/3, 1]
    grad = lovasz_grad(torch.tensor([1.0, 0.0, 1.0]))
    torch.testing.assert_close(grad, torch.tensor([0.5, 1 / 6, 1 / 3]))


def test_lovasz_softmax_equals_extension_definition() -> None:
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 5, 6, 7, generator=gen)
    labels = torch.randint(0, 4, (2, 6, 7), generator=gen)  # class 4 absent
    probs = logits.softmax(1)
    got = lovasz_softmax(probs, labels)
    flat = probs.movedim(1, -1).reshape(-1, 5).numpy().astype(np.float64)
    assert float(got) == pytest.approx(_reference(flat, labels.reshape(-1).numpy()), abs=1e-5)


def test_lovasz_of_hard_predictions_is_one_minus_iou() -> None:
    gen = torch.Generator().manual_seed(1)
    labels = torch.randint(0, 3, (1, 50), generator=gen)
    pred = torch.where(torch.rand(1, 50, generator=gen) < 0.3, (labels + 1) % 3, labels)
    probs = F.one_hot(pred, 3).float().movedim(-1, 1)  # (1, 3, 50)
    ious = []
    for c in range(3):
        inter = ((pred == c) & (labels == c)).sum().item()
        union = ((pred == c) | (labels == c)).sum().item()
        ious.append(inter / union)
    assert float(lovasz_softmax(probs, labels)) == pytest.approx(1 - np.mean(ious), abs=1e-6)


def test_ignore_and_mask_drop_voxels() -> None:
    gen = torch.Generator().manual_seed(2)
    logits = torch.randn(1, 4, 30, generator=gen)
    labels = torch.randint(0, 4, (1, 30), generator=gen)
    mask = torch.rand(1, 30, generator=gen) < 0.6
    probs = logits.softmax(1)
    kept = lovasz_softmax(probs[..., mask[0]], labels[..., mask[0]])
    torch.testing.assert_close(lovasz_softmax(probs, labels, mask=mask), kept)
    ignored = labels.masked_fill(~mask, 3)
    keep = ignored[0] != 3
    expected = lovasz_softmax(probs[..., keep], ignored[..., keep])
    torch.testing.assert_close(lovasz_softmax(probs, ignored, ignore=3), expected)
    assert float(lovasz_softmax(logits, labels, max_voxels=10, from_logits=True)) > 0


def test_all_classes_penalises_an_absent_class_and_shapes_are_checked() -> None:
    labels = torch.zeros(1, 4, dtype=torch.int64)
    probs = torch.tensor([[[0.9, 0.8, 0.7, 0.6], [0.1, 0.2, 0.3, 0.4]]])
    present = lovasz_softmax(probs, labels)
    every = lovasz_softmax(probs, labels, classes="all")
    # absent class 1 adds its largest probability 0.4 to the mean
    assert float(every) == pytest.approx((float(present) + 0.4) / 2, abs=1e-6)
    with pytest.raises(InputError, match="labels"):
        lovasz_softmax(probs, labels[:, :3])


def test_sample_rows_are_distinct_uniform_and_follow_the_torch_seed() -> None:
    torch.manual_seed(7)
    first = sample_rows(1000, 300, torch.device("cpu"))
    torch.manual_seed(7)
    assert torch.equal(sample_rows(1000, 300, torch.device("cpu")), first)
    assert first.dtype == torch.int64 and len(set(first.tolist())) == 300
    assert int(first.min()) >= 0 and int(first.max()) < 1000
    counts = torch.zeros(20)
    for _ in range(2000):
        counts += torch.bincount(sample_rows(20, 5, torch.device("cpu")), minlength=20)
    # each index drawn with probability 5 / 20: 500 of 2000 times, binomial sd 19
    assert float((counts - 500).abs().max()) < 100


@pytest.mark.parametrize("classes", ["present", "all"])
@pytest.mark.parametrize("threads", [1, 2])
def test_engine_lovasz_equals_torch_in_value_and_gradient(classes: str, threads: int) -> None:
    gen = torch.Generator().manual_seed(4)
    logits = torch.randn(700, 18, generator=gen) * 3
    logits[:50] = 0.0  # rows of equal probabilities: ties in every class
    labels = torch.randint(0, 12, (700,), generator=gen)  # classes 12..17 absent
    labels[labels == 5] = 17
    leaves = [logits.clone().requires_grad_(), logits.clone().requires_grad_()]
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        engine = lovasz_softmax_flat(leaves[0].softmax(1), labels, classes)
    finally:
        torch.set_num_threads(before)
    reference = lovasz_softmax_torch(leaves[1].softmax(1), labels, classes)
    assert float(engine.detach()) == pytest.approx(float(reference.detach()), abs=1e-6)
    (2 * engine).backward()
    (2 * reference).backward()
    found, expected = leaves[0].grad, leaves[1].grad
    torch.testing.assert_close(found[50:], expected[50:], rtol=1e-4, atol=1e-7)
    # tied rows may split their share in any order; its sum is fixed (equal rows: one Jacobian)
    torch.testing.assert_close(found[:50].sum(0), expected[:50].sum(0), rtol=1e-4, atol=1e-7)


def test_engine_lovasz_falls_back_off_its_form_and_names_bad_labels() -> None:
    gen = torch.Generator().manual_seed(5)
    probs = torch.rand(40, 4, generator=gen, dtype=torch.float64)
    labels = torch.randint(0, 4, (40,), generator=gen)
    double = lovasz_softmax_flat(probs, labels)  # float64: torch's
    assert double.dtype == torch.float64
    assert float(double) == pytest.approx(float(lovasz_softmax_flat(probs.float(), labels)))
    with pytest.raises(InputError, match="label 4 at row 0 is not a class"):
        lovasz_softmax_flat(probs.float(), torch.full((40,), 4))
    assert float(lovasz_softmax_flat(torch.zeros(0, 4), torch.zeros(0, dtype=torch.int64))) == 0


@pytest.mark.parametrize("weighted", [False, True])
def test_fused_cross_entropy_equals_torch_in_value_and_gradient(weighted: bool) -> None:
    # 1000 rows of 18 classes (blocks of the engine, and a partial one), scores up to +-30
    gen = torch.Generator().manual_seed(0)
    scores = torch.randn(1000, 18, generator=gen) * 10
    labels = torch.randint(0, 18, (1000,), generator=gen)
    weight = torch.rand(18, generator=gen) + 0.1 if weighted else None
    pick = torch.randint(0, 1000, (300,), generator=gen)  # with repeats, as the tokenizer's
    extra = torch.randn(300, 18, generator=gen)  # a second loss on the sample
    grads = []
    for fused in (True, False):
        rows = scores.clone().requires_grad_()
        if fused:
            loss, sample = cross_entropy(rows, labels, weight, pick)
        else:
            loss, sample = F.cross_entropy(rows, labels, weight=weight), rows[pick]
        assert sample is not None
        torch.testing.assert_close(sample, scores[pick])
        (2.5 * loss + (sample * extra).sum()).backward()
        grads.append((loss.detach(), rows.grad))
    (fused_loss, fused_grad), (torch_loss, torch_grad) = grads
    torch.testing.assert_close(fused_loss, torch_loss)
    torch.testing.assert_close(fused_grad, torch_grad, rtol=1e-5, atol=1e-7)


def test_fused_cross_entropy_falls_back_and_refuses_a_second_backward() -> None:
    scores, labels = torch.randn(6, 3), torch.tensor([0, 1, 2, 2, 1, 0])
    with torch.no_grad():  # no gradient wanted: torch's own, the same value
        loss, sample = cross_entropy(scores, labels)
    assert sample is None
    torch.testing.assert_close(loss, F.cross_entropy(scores, labels))
    rows = scores.clone().requires_grad_()
    loss, _ = cross_entropy(rows, labels)
    loss.backward(retain_graph=True)
    with pytest.raises(RuntimeError, match="ran twice"):
        loss.backward()
    with pytest.raises(InputError, match="labels: label 3 at row 1"):
        cross_entropy(rows, torch.tensor([0, 3, 0, 0, 0, 0]))
    with pytest.raises(InputError, match="labels: expected one label per row"):
        _bevflow.softmax_cross_entropy(scores.numpy(), labels[:5].numpy())
    with pytest.raises(InputError, match="scores: expected a \\(M, C\\) float32 array"):
        _bevflow.softmax_cross_entropy(scores.double().numpy(), labels.numpy())
