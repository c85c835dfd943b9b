"""VQ-Mamba tokenizer: paper-preset shapes, overfitting one batch, causality, repeatability."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from fsfnet.errors import InputError
from fsfnet.models.tokenizer import Tokenizer, TokenizerConfig


def _boxes(gen: torch.Generator, frames: int, size: int, height: int, boxes: int) -> torch.Tensor:
    """Frames of random labelled boxes, drawn afresh each frame: copying a frame is poor."""
    out = torch.full((frames, size, size, height), 17, dtype=torch.int64)
    for t in range(frames):
        for _ in range(boxes):
            x0, y0 = torch.randint(0, size - 6, (2,), generator=gen).tolist()
            dx, dy, dz = torch.randint(3, 7, (3,), generator=gen).tolist()
            out[t, x0 : x0 + dx, y0 : y0 + dy, :dz] = int(torch.randint(0, 17, (1,), generator=gen))
    return out


def _iou(pred: torch.Tensor, truth: torch.Tensor) -> float:
    p, g = pred != 17, truth != 17
    return float((p & g).sum() / (p | g).sum())


def _small_config(**changes: object) -> TokenizerConfig:
    # 8 heights, no dead-code restarts: one 4 x 4 x 4 batch holds only 64 latent vectors.
    base = dataclasses.replace(TokenizerConfig.tiny(), dead_threshold=0.0)
    return dataclasses.replace(base, **changes)


def _tokenizer(cfg: TokenizerConfig) -> Tokenizer:
    return Tokenizer(cfg, height=8)


def test_paper_preset_shapes_on_a_full_sequence() -> None:
    torch.manual_seed(0)
    cfg = TokenizerConfig.paper()
    assert (cfg.num_codes, cfg.code_dim, cfg.downsample) == (512, 128, 4)
    # Lovasz on a voxel sample: sorting all 2.56 M voxels per class would dominate the test.
    tokenizer = Tokenizer(dataclasses.replace(cfg, lovasz_voxels=100_000), height=16)
    frames = torch.randint(0, 18, (1, 4, 200, 200, 16))
    with torch.no_grad():
        logits, losses = tokenizer(frames)
    assert logits.shape == (1, 4, 18, 200, 200, 16)
    assert set(losses) >= {"loss", "ce", "lovasz", "vq", "perplexity", "live_codes"}
    assert torch.isfinite(losses["loss"]) and 1 <= losses["live_codes"] <= 512


def test_tiny_tokenizer_overfits_one_batch_far_above_copying() -> None:
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    frames = _boxes(gen, 4, 16, 8, 3)[None]  # (1, 4, 16, 16, 8)
    copy_iou = sum(_iou(frames[:, t - 1], frames[:, t]) for t in range(1, 4)) / 3
    tokenizer = _tokenizer(_small_config())
    optimizer = torch.optim.Adam(tokenizer.parameters(), lr=5e-3)
    first = None
    for _ in range(100):
        _, losses = tokenizer(frames)
        optimizer.zero_grad()
        losses["loss"].backward()
        optimizer.step()
        first = float(losses["loss"].detach()) if first is None else first
    tokenizer.eval()
    with torch.no_grad():
        recon = tokenizer.decode(tokenizer.encode(frames)).argmax(2)
    assert float(losses["loss"].detach()) < 0.3 * first
    assert copy_iou < 0.2
    assert _iou(recon, frames) > 0.45 > 2 * copy_iou


def test_temporal_mamba_is_causal_and_can_be_ablated() -> None:
    torch.manual_seed(1)
    gen = torch.Generator().manual_seed(1)
    frames = _boxes(gen, 6, 16, 8, 3)[None]
    tokenizer = _tokenizer(_small_config()).eval()
    torch.testing.assert_close(tokenizer.encode(frames)[:, :4], tokenizer.encode(frames[:, :4]))
    latents = tokenizer.latents(frames)
    later = frames.clone()
    later[:, 5] = 17
    assert torch.equal(tokenizer.latents(later)[:, :5], latents[:, :5])
    assert not torch.equal(tokenizer.latents(later)[:, 5], latents[:, 5])
    plain = _tokenizer(_small_config(temporal_mamba=False))
    assert len(plain.temporal) == 0
    codes = plain.eval().encode(frames)
    assert codes.shape == (1, 6, 4, 4) and codes.dtype == torch.int64
    assert plain.decode(codes).shape == (1, 6, 18, 16, 16, 8)


def test_seeded_training_is_repeatable_and_state_round_trips() -> None:
    gen = torch.Generator().manual_seed(2)
    frames = _boxes(gen, 2, 16, 8, 2)[None]

    def run() -> tuple[list[float], Tokenizer]:
        torch.manual_seed(3)
        tokenizer = _tokenizer(_small_config(dead_threshold=1.0, lovasz_voxels=500))
        optimizer = torch.optim.Adam(tokenizer.parameters(), lr=1e-3)
        history = []
        for _ in range(3):
            _, losses = tokenizer(frames)
            optimizer.zero_grad()
            losses["loss"].backward()
            optimizer.step()
            history.append(float(losses["loss"].detach()))
        return history, tokenizer

    (first, model), (second, _) = run(), run()
    assert first == second
    twin = _tokenizer(_small_config(dead_threshold=1.0, lovasz_voxels=500))
    twin.load_state_dict(model.state_dict())
    assert torch.equal(twin.eval().encode(frames), model.eval().encode(frames))


def test_bad_frames_raise_input_error() -> None:
    tokenizer = _tokenizer(_small_config())
    with pytest.raises(InputError, match="int64"):
        tokenizer(torch.zeros(1, 2, 16, 16, 8, dtype=torch.uint8))
    with pytest.raises(InputError, match="divisible"):
        tokenizer(torch.zeros(1, 2, 18, 16, 8, dtype=torch.int64))
    with pytest.raises(InputError, match="labels"):
        tokenizer(torch.full((1, 2, 16, 16, 8), 18, dtype=torch.int64))


def test_train_crop_cuts_training_batches_only() -> None:
    torch.manual_seed(6)
    frames = torch.randint(0, 18, (1, 2, 16, 16, 8))
    tokenizer = _tokenizer(_small_config(train_crop=8))
    logits, _ = tokenizer(frames)
    assert logits.shape == (1, 2, 18, 8, 8, 8)
    with torch.no_grad():
        assert tokenizer.eval()(frames)[0].shape == (1, 2, 18, 16, 16, 8)


def test_balanced_cross_entropy_weights_match_hand_computation() -> None:
    tokenizer = _tokenizer(_small_config(ce_balance=0.5))
    labels = torch.tensor([17] * 12 + [4] * 3 + [11])  # shares 12/16, 3/16, 1/16
    weights = tokenizer._class_weights(labels)
    assert weights is not None
    share = np.array([12, 3, 1]) / 16
    raw = share**-0.5
    expected = raw * 16 / (raw * [12, 3, 1]).sum()
    np.testing.assert_allclose(weights[[17, 4, 11]].numpy(), expected, rtol=1e-5)
    assert float((weights[labels]).mean()) == pytest.approx(1.0)
    assert _tokenizer(_small_config(ce_balance=0.0))._class_weights(labels) is None


def test_head_layout_gain_and_height_bias() -> None:
    torch.manual_seed(7)
    for head in ("table", "conv"):
        cfg = _small_config(class_head=head, height_bias=True, logit_gain=3.0)
        tokenizer = _tokenizer(cfg).eval()
        last = tokenizer.decoder.net[-1]
        with torch.no_grad():  # head silent: the logits are the biases alone
            last.weight.zero_()
            last.bias.zero_()
            tokenizer.height_bias.copy_(torch.randn(8, 18))
        logits = tokenizer.decode(
            torch.zeros(1, 2, 4, 4, dtype=torch.int64)
        )  # (1, 2, 18, 16, 16, 8)
        expected = tokenizer.class_bias[:, None] + 3.0 * tokenizer.height_bias.t()  # (18, z)
        torch.testing.assert_close(logits[0, 1, :, 5, 9], expected.detach())
    with pytest.raises(InputError, match="class_head"):
        _tokenizer(_small_config(class_head="mlp"))


def test_table_head_equals_its_formula_in_values_and_gradients() -> None:
    torch.manual_seed(9)
    tokenizer = _tokenizer(_small_config(height_bias=True, logit_gain=3.0))
    with torch.no_grad():
        tokenizer.height_bias.copy_(torch.randn(8, 18))
    latents = torch.randn(1, 2, 4, 4, tokenizer.cfg.code_dim)
    weights = torch.randn(1, 2, 16, 16, 8, 18)
    params = (tokenizer.embed.weight, tokenizer.class_bias, tokenizer.height_bias)
    logits = tokenizer._decode_latents(latents, (16, 16, 8))  # (b, t, x, y, z, k)
    got = torch.autograd.grad((logits * weights).sum(), params)
    maps = latents.reshape(2, 4, 4, -1).permute(0, 3, 1, 2)
    feats = tokenizer.decoder(maps).reshape(1, 2, 8, -1, 16, 16).permute(0, 1, 4, 5, 2, 3)
    bias = tokenizer.class_bias + 3.0 * tokenizer.height_bias
    expected = bias + 3.0 * (feats @ tokenizer.embed.weight.t())
    want = torch.autograd.grad((expected * weights).sum(), params)
    torch.testing.assert_close(logits, expected, rtol=1e-5, atol=1e-5)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_zero_initialised_temporal_mamba_starts_as_identity() -> None:
    torch.manual_seed(8)
    frames = torch.randint(0, 18, (1, 3, 16, 16, 8))
    zero = _tokenizer(_small_config(temporal_zero_init=True)).eval()
    plain = _tokenizer(_small_config(temporal_mamba=False)).eval()
    plain.load_state_dict(zero.state_dict(), strict=False)  # same encoder, no temporal layers
    with torch.no_grad():
        torch.testing.assert_close(zero.latents(frames), plain.latents(frames))
        assert not torch.equal(
            _tokenizer(_small_config(temporal_zero_init=False)).latents(frames),
            _tokenizer(_small_config(temporal_mamba=False)).latents(frames),
        )


@pytest.mark.parametrize("local", [True, False])
def test_local_codes_depend_on_their_own_columns_only(local: bool) -> None:
    # Two sequences that differ in one 4 x 4 column block of every frame: with local codes
    # every other token keeps its pre-quantization vector (so its code), whatever the
    # neighbour holds; the conv encoder (3x3 kernels, GroupNorm over the map) moves them all.
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    tokenizer = _tokenizer(_small_config(local_codes=local)).eval()
    frames = _boxes(gen, 3, 16, 8, 4)[None]  # (1, 3, 16, 16, 8), tokens 4 x 4
    other = frames.clone()
    other[:, :, 4:8, 8:12] = torch.randint(0, 18, (1, 3, 4, 4, 8), generator=gen)
    with torch.no_grad():
        a, b = tokenizer.latents(frames), tokenizer.latents(other)  # (1, 3, 4, 4, c)
    moved = (a - b).abs().amax(dim=(0, 1, 4))  # (4, 4): largest change per token
    assert moved[1, 2] > 1e-3  # the changed token itself
    others = torch.ones(4, 4, dtype=torch.bool)
    others[1, 2] = False
    if local:
        assert float(moved[others].max()) < 1e-5
    else:
        assert float(moved[others].min()) > 1e-4
