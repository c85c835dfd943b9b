"""U-Mamba predictor and the VQ-Mamba wrapper: shapes, learning, targets, repeatability."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from fsfnet.errors import InputError
from fsfnet.models.predictor import Predictor, PredictorConfig, VQMamba
from fsfnet.models.tokenizer import TokenizerConfig

# The sizes a predictor takes from the tokenizer (64 codes of width 16) and the data.
SIZES = {"num_codes": 64, "code_dim": 16, "history": 4, "future": 4}


def _small(**changes: object) -> PredictorConfig:
    """The tiny predictor, in the paper's form unless ``ego_align=True``."""
    fields: dict[str, object] = {"ego_align": False, **changes}
    return dataclasses.replace(PredictorConfig.tiny(), **fields)


def _predictor(cfg: PredictorConfig, **sizes: int) -> Predictor:
    return Predictor(cfg, **{**SIZES, **sizes})


def _vq(
    tokenizer: TokenizerConfig, predictor: PredictorConfig, height: int, future: int = 4
) -> VQMamba:
    return VQMamba(tokenizer, predictor, height=height, history=4, future=future)


def test_paper_preset_shapes() -> None:
    torch.manual_seed(0)
    cfg = PredictorConfig.paper()
    assert len(cfg.channels) == 3
    predictor = Predictor(cfg, num_codes=512, code_dim=128, history=4, future=4)
    history = torch.randint(0, 512, (1, 4, 50, 50))
    future = torch.randint(0, 512, (1, 4, 50, 50))
    with torch.no_grad():
        logits, losses = predictor(history, future)
    assert logits.shape == (1, 4, 512, 50, 50)
    # untrained: cross-entropy near log(512) = 6.24
    assert abs(float(losses["loss"]) - 6.24) < 1.0


def test_loss_decreases_and_predict_returns_codes() -> None:
    torch.manual_seed(1)
    predictor = _predictor(_small())
    history = torch.randint(0, 64, (2, 4, 12, 12))
    future = history.roll(1, dims=3)  # a learnable map: the last frame shifted
    optimizer = torch.optim.Adam(predictor.parameters(), lr=5e-3)
    losses_seen = []
    for _ in range(10):
        _, losses = predictor(history, future)
        optimizer.zero_grad()
        losses["loss"].backward()
        optimizer.step()
        losses_seen.append(float(losses["loss"].detach()))
    assert losses_seen[-1] < 0.85 * losses_seen[0], losses_seen
    codes = predictor.predict(history)
    assert codes.shape == (2, 4, 12, 12) and codes.dtype == torch.int64
    assert 0 <= int(codes.min()) and int(codes.max()) < 64
    with pytest.raises(InputError, match="history_codes"):
        predictor(history[:, :3])
    with pytest.raises(InputError, match="lie in"):
        predictor(history + 64)


def test_seeded_runs_are_repeatable() -> None:
    history = torch.randint(0, 64, (1, 4, 8, 8), generator=torch.Generator().manual_seed(2))

    def run() -> list[float]:
        torch.manual_seed(4)
        predictor = _predictor(_small(orders=("row", "col")))
        optimizer = torch.optim.SGD(predictor.parameters(), lr=0.1)
        seen = []
        for _ in range(2):
            _, losses = predictor(history, history)
            optimizer.zero_grad()
            losses["loss"].backward()
            optimizer.step()
            seen.append(float(losses["loss"].detach()))
        return seen

    assert run() == run()


def test_vq_mamba_targets_and_forecast_probs() -> None:
    torch.manual_seed(5)
    tok_cfg = dataclasses.replace(
        TokenizerConfig.tiny(), num_codes=64, code_dim=16, dead_threshold=0.0
    )
    model = _vq(tok_cfg, _small(), height=8).eval()
    torch.testing.assert_close(model.predictor.embed.weight, model.tokenizer.quantizer.codebook)
    frames = torch.randint(0, 18, (1, 8, 16, 16, 8))
    history, future = frames[:, :4], frames[:, 4:]
    inputs, future_codes = model.target_codes(history, future)
    history_codes = inputs["history_codes"]
    assert torch.equal(history_codes, model.tokenizer.encode(history))  # causal temporal Mamba
    assert torch.equal(model.history_inputs(history)["history_codes"], history_codes)
    assert torch.equal(future_codes, model.tokenizer.encode(frames)[:, 4:])
    logits, losses = model.predictor(future_codes=future_codes, **inputs)
    assert logits.shape == (1, 4, 64, 4, 4) and "loss" in losses
    probs = model.forecast_probs(history)
    assert probs.shape == (1, 4, 18, 16, 16, 8)
    torch.testing.assert_close(probs.sum(2), torch.ones(1, 4, 16, 16, 8))
    expected = model.tokenizer.decode(model.predictor.predict(history_codes)).argmax(2)
    assert torch.equal(probs.argmax(2), expected)


def test_copy_prior_starts_at_copying_the_last_codes_and_learns() -> None:
    torch.manual_seed(6)
    history = torch.randint(0, 64, (2, 4, 8, 8))
    copying = _predictor(_small(copy_prior=8.0))
    assert torch.equal(copying.predict(history), history[:, -1:].expand(2, 4, 8, 8))
    uniform = _predictor(_small(copy_prior=0.0))
    assert float((uniform.predict(history) == history[:, -1:]).float().mean()) < 0.2
    _, losses = copying(history, history[:, :4])
    losses["loss"].backward()
    grad = copying.copy_logit.grad
    assert grad is not None and grad.shape == (4,)
    # the last frame is the target of future frame 3 only: only its bonus should grow
    assert grad[3] < 0 and (grad[:3] > 0).all()


def _tokenizer_cfg() -> TokenizerConfig:
    return dataclasses.replace(
        TokenizerConfig.tiny(), num_codes=64, code_dim=16, dead_threshold=0.0
    )


def test_aligned_predictor_predicts_each_future_frame_from_its_own_view() -> None:
    torch.manual_seed(7)
    predictor = _predictor(_small(ego_align=True, copy_prior=8.0))
    codes = torch.randint(0, 64, (2, 4, 4, 8, 8))  # (b, f, t, h, w)
    covered = torch.rand(2, 4, 4, 8, 8)
    # the copy bonus starts at the last frame seen from each future frame
    assert torch.equal(predictor.predict(codes, covered), codes[:, :, -1])
    target = codes[:, :, -1].roll(1, dims=3)
    logits, losses = predictor(codes, target, covered)
    assert logits.shape == (2, 4, 64, 8, 8)
    assert float(losses["repeat_accuracy"]) == float((codes[:, :, -1] == target).float().mean())
    losses["loss"].backward()
    assert predictor.horizon_embed is not None and predictor.horizon_embed.weight.grad is not None
    # future frame 0 is predicted from its own view only
    other = codes.clone()
    other[:, 1:] = torch.randint(0, 64, other[:, 1:].shape)
    with torch.no_grad():
        first = predictor(codes, covered=covered)[0][:, 0]
        again = predictor(other, covered=covered)[0][:, 0]
    torch.testing.assert_close(first, again)
    with pytest.raises(InputError, match="covered"):
        predictor(codes)
    with pytest.raises(InputError, match="ego_align"):
        predictor(codes[:, 0], covered=covered[:, 0])


def test_aligned_vq_mamba_targets_are_the_codes_it_forecasts_from() -> None:
    from test_ego_align import _constant_drive

    torch.manual_seed(8)
    frames = torch.from_numpy(_constant_drive(0, 0.05).astype("int64"))[None]
    frames = frames[:, :, 8:56, 8:56]  # (1, 7, 48, 48, 16)
    history, future = frames[:, :4], frames[:, 4:7]
    model = _vq(_tokenizer_cfg(), _small(ego_align=True), height=16, future=3).eval()
    inputs, future_codes = model.target_codes(history, future)
    assert inputs["history_codes"].shape == (1, 3, 4, 12, 12)
    assert inputs["covered"].shape == (1, 3, 4, 12, 12)
    assert 0.0 <= float(inputs["covered"].min()) and float(inputs["covered"].max()) == 1.0
    # causal temporal Mamba: the history's codes do not depend on the target frame
    alone = model.history_inputs(history)
    assert torch.equal(alone["history_codes"], inputs["history_codes"])
    torch.testing.assert_close(alone["covered"], inputs["covered"])
    aligned, _ = model.aligned(history)
    expected = model.tokenizer.encode(torch.cat([aligned[:, 2], future[:, 2:3]], 1))[:, -1]
    assert torch.equal(future_codes[:, 2], expected)
    probs = model.forecast_probs(history)
    assert probs.shape == (1, 3, 18, 48, 48, 16)


def test_expected_decoding_decodes_the_mean_code_vector() -> None:
    torch.manual_seed(9)
    model = _vq(_tokenizer_cfg(), _small(decode="expected"), height=8).eval()
    history = torch.randint(0, 18, (1, 4, 16, 16, 8))
    logits, _ = model.predictor(model.tokenizer.encode(history))
    weights = logits.softmax(2)  # (b, f, k, h, w)
    codebook = model.tokenizer.quantizer.codebook
    mean = (weights[:, :, :, None] * codebook[None, None, :, :, None, None]).sum(2)
    expected = model.tokenizer.decode_latents(mean.permute(0, 1, 3, 4, 2)).softmax(2)
    torch.testing.assert_close(model.forecast_probs(history), expected)
    # argmax decoding of the same weights is the decoding of the most likely codes
    model.predictor.cfg.decode = "argmax"
    codes = logits.argmax(2)
    torch.testing.assert_close(
        model.forecast_probs(history), model.tokenizer.decode(codes).float().softmax(2)
    )
    with pytest.raises(InputError, match="decode"):
        _predictor(_small(decode="mode"))
