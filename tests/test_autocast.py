"""Mixed precision: training steps under autocast run and keep what must stay float32.

CUDA is not here; CPU autocast to bfloat16 casts convolutions and matmuls the same way, so
it catches dtype clashes and precision loss before a GPU run does.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from fsfnet.models.fusion import FusionConfig, QualityFusion
from fsfnet.models.planning import PlanningConfig, PlanningHead
from fsfnet.models.predictor import Predictor, PredictorConfig
from fsfnet.models.quantizer import VectorQuantizer

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _half() -> torch.autocast:
    return torch.autocast("cpu", dtype=torch.bfloat16)


@pytest.mark.parametrize("aligned", [False, True])
def test_predictor_trains_under_autocast(aligned: bool) -> None:
    torch.manual_seed(0)
    cfg = dataclasses.replace(PredictorConfig.tiny(), ego_align=aligned)
    predictor = Predictor(cfg, num_codes=64, code_dim=16, history=4, future=4)
    shape = (1, 4, 4, 8, 8) if aligned else (1, 4, 8, 8)
    history = torch.randint(0, 64, shape)
    covered = torch.rand(shape) if aligned else None
    target = (history[:, :, -1] if aligned else history).roll(1, dims=-1)
    with _half():
        logits, losses = predictor(history, target, covered)
    assert logits.dtype == torch.float32
    losses["loss"].backward()
    assert all(p.grad is not None for p in predictor.parameters() if p.requires_grad)


def test_fusion_trains_under_autocast() -> None:
    torch.manual_seed(0)
    fusion = QualityFusion(
        dataclasses.replace(
            FusionConfig.tiny(), quality_inputs=False, trust_floor=0.0, trust_floor_margin=None
        ),
        heights=16,
    )
    gen = torch.Generator().manual_seed(1)
    bev = torch.randint(0, 18, (1, 2, 8, 8, 16), generator=gen)
    probs = torch.softmax(torch.randn(1, 2, 18, 8, 8, 16, generator=gen), dim=2)
    target = torch.randint(0, 18, (1, 2, 8, 8, 16), generator=gen)
    with _half():
        out, losses = fusion(bev, probs, target)
    assert out.logits.dtype == torch.float32
    assert torch.isfinite(losses["loss"])
    losses["loss"].backward()
    reference, _ = fusion(bev, probs, target)
    # the untrained U-Net head is zero, so the logits are the full-precision coarse fusion
    torch.testing.assert_close(out.logits, reference.logits.detach())


def test_planning_keeps_metre_positions_in_float32() -> None:
    torch.manual_seed(0)
    head = PlanningHead(PlanningConfig.tiny(), feature_dim=16)
    # the fused features come out of the U-Net in bfloat16 under autocast
    features = torch.randn(1, 4, head.feature_dim, 8, 8).bfloat16()
    steps = torch.arange(-3, 1, dtype=torch.float32) * 4.1  # 4.1 m per frame
    history = torch.stack([steps, torch.zeros(4)], dim=-1)[None]
    with _half():
        traj, _ = head(features, history)
    # untrained: constant velocity, exact in float32 (bfloat16 gives 16.375 for 16.4)
    expected = torch.tensor([4.1, 8.2, 12.3, 16.4])
    torch.testing.assert_close(traj[0, :, 0], expected)


def test_nearest_code_ignores_autocast() -> None:
    gen = torch.Generator().manual_seed(0)
    # vectors far from the origin: the squared norms dwarf their differences
    codebook = 2 + 0.3 * torch.randn(64, 32, generator=gen)
    z = 2 + 0.3 * torch.randn(2000, 32, generator=gen)
    vq = VectorQuantizer(64, 32).eval()
    vq.codebook.data.copy_(codebook)
    vq.initialized.fill_(True)
    with _half():
        picked = vq.nearest(z)
    dists = ((z.double().numpy()[:, None] - codebook.double().numpy()[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(picked.numpy(), dists.argmin(1))
