"""Vector quantizer: nearest code, straight-through, EMA update, dead-code restart, state."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fsfnet.errors import InputError
from fsfnet.models.quantizer import VectorQuantizer


def _quantizer(codebook: torch.Tensor, **kwargs) -> VectorQuantizer:
    vq = VectorQuantizer(codebook.shape[0], codebook.shape[1], **kwargs)
    vq.codebook.data.copy_(codebook)
    vq.ema_sum.copy_(codebook)
    vq.initialized.fill_(True)
    return vq


def test_nearest_matches_brute_force() -> None:
    gen = torch.Generator().manual_seed(0)
    codebook, z = torch.randn(16, 5, generator=gen), torch.randn(40, 5, generator=gen)
    vq = _quantizer(codebook).eval()
    quantized, indices, losses = vq(z)
    dists = ((z.numpy()[:, None] - codebook.numpy()[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(indices.numpy(), dists.argmin(1))
    torch.testing.assert_close(quantized, codebook[indices])
    assert losses["live_codes"] == len(np.unique(dists.argmin(1)))


def test_straight_through_gradient() -> None:
    gen = torch.Generator().manual_seed(1)
    vq = _quantizer(torch.randn(8, 4, generator=gen)).eval()
    z = torch.randn(2, 3, 4, generator=gen, requires_grad=True)
    weights = torch.randn(2, 3, 4, generator=gen)
    quantized, indices, _ = vq(z)
    assert indices.shape == (2, 3)
    (quantized * weights).sum().backward()
    torch.testing.assert_close(z.grad, weights)


def test_ema_update_matches_hand_computation() -> None:
    codebook = torch.tensor([[0.0, 0.0], [10.0, 10.0], [-10.0, 5.0]])
    vq = _quantizer(codebook, decay=0.9, dead_threshold=0.0, eps=0.0).train()
    z = torch.tensor([[1.0, 0.0], [0.0, 1.0], [9.0, 9.0]])  # codes 0, 0, 1; code 2 unused
    vq(z)
    count = 0.9 * 1.0 + 0.1 * np.array([2.0, 1.0, 0.0])
    sums = 0.9 * codebook.numpy() + 0.1 * np.array([[1.0, 1.0], [9.0, 9.0], [0.0, 0.0]])
    np.testing.assert_allclose(vq.ema_count.numpy(), count, rtol=1e-6)
    np.testing.assert_allclose(vq.codebook.numpy(), sums / count[:, None], rtol=1e-5)
    vq.eval()
    before = vq.codebook.clone()
    vq(z)
    torch.testing.assert_close(vq.codebook, before)  # no update in eval mode


def test_dead_code_restart_takes_batch_vectors() -> None:
    codebook = torch.tensor([[0.0, 0.0], [100.0, 100.0]])  # code 1 is never chosen
    vq = _quantizer(codebook, decay=0.5, dead_threshold=0.6).train()
    z = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    vq(z)  # count of code 1: 0.5 * 1 = 0.5 < 0.6 -> restarted on a row of z
    assert any(torch.equal(vq.codebook[1], row) for row in z)
    assert vq.ema_count[1] == pytest.approx(0.6)


def test_first_training_batch_seeds_codebook_and_state_round_trips() -> None:
    torch.manual_seed(2)
    vq = VectorQuantizer(8, 3).train()
    z = torch.randn(50, 3) + 5.0
    vq(z)
    assert bool(vq.initialized)
    assert vq.codebook.mean() > 3.0  # seeded from the data (mean 5), not the N(0, 1) init
    twin = VectorQuantizer(8, 3)
    twin.load_state_dict(vq.state_dict())
    for name in ("codebook", "ema_count", "ema_sum", "initialized"):
        torch.testing.assert_close(getattr(twin, name), getattr(vq, name))
    torch.testing.assert_close(twin.eval()(z)[1], vq.eval()(z)[1])


def test_perplexity_of_uniform_usage_and_codebook_loss_without_ema() -> None:
    codebook = torch.eye(4)
    vq = _quantizer(codebook).eval()
    _, _, losses = vq(codebook.repeat(3, 1))
    assert losses["perplexity"] == pytest.approx(4.0)
    learned = VectorQuantizer(4, 4, ema=False)
    assert isinstance(learned.codebook, torch.nn.Parameter)
    z = torch.randn(10, 4, requires_grad=True)
    learned.eval()(z)[2]["vq"].backward()
    assert learned.codebook.grad is not None and learned.codebook.grad.abs().sum() > 0
    with pytest.raises(InputError, match="code width"):
        vq(torch.randn(3, 5))
    with pytest.raises(InputError, match="indices"):
        vq.lookup(torch.tensor([7]))


def test_kmeans_seed_finds_the_cluster_centres() -> None:
    torch.manual_seed(3)
    centres = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    z = (centres[:, None] + 0.1 * torch.randn(4, 30, 2)).reshape(-1, 2)  # 4 tight clusters
    means = z.reshape(4, 30, 2).mean(1).numpy()
    # Lloyd from random rows may merge clusters; retry seeds until one seed is not degenerate,
    # then the refined codebook must equal the cluster means (a plain NumPy mean per cluster).
    for seed in range(10):
        torch.manual_seed(seed)
        vq = VectorQuantizer(4, 2, kmeans_iters=10, dead_threshold=0.0, decay=0.0).train()
        vq._seed(z)
        found = vq.codebook.numpy()
        order = [int(np.argmin(((found - m) ** 2).sum(1))) for m in means]
        if len(set(order)) == 4:
            np.testing.assert_allclose(found[order], means, atol=1e-5)
            break
    else:
        pytest.fail("k-means seeding never separated four far-apart clusters")
    plain = VectorQuantizer(4, 2, kmeans_iters=0)
    torch.manual_seed(0)
    plain._seed(z)
    assert any(torch.equal(plain.codebook[0], row) for row in z)  # random rows, unrefined
