"""Quality Fusion: shapes, gradients, the gate, the class weights, and that it learns."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fsfnet.errors import InputError
from fsfnet.losses import lovasz_softmax, lovasz_softmax_flat
from fsfnet.models.fusion import (
    FusionConfig,
    QualityFusion,
    class_weight_ranks,
    window_reconstruction,
)

C = 18


pytestmark = pytest.mark.usefixtures("one_torch_thread")


# The tiny sizes with the paper's inputs (no trust maps), as most tests here feed the fusion.
PAPER_INPUTS = dataclasses.replace(
    FusionConfig.tiny(), quality_inputs=False, trust_floor=0.0, trust_floor_margin=None
)


def _inputs(
    b: int = 2, f: int = 2, x: int = 12, y: int = 10, z: int = 16, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    bev = torch.randint(0, C, (b, f, x, y, z), generator=gen)
    probs = torch.softmax(3 * torch.randn(b, f, C, x, y, z, generator=gen), dim=2)
    target = torch.randint(0, C, (b, f, x, y, z), generator=gen)
    return bev, probs, target


def test_shapes_and_loss_terms() -> None:
    torch.manual_seed(0)
    fusion = QualityFusion(PAPER_INPUTS, heights=16)
    bev, probs, target = _inputs()
    out, losses = fusion(bev, probs, target)
    assert out.logits.shape == (2, 2, C, 12, 10, 16)
    assert out.features.shape == (2, 2, fusion.feature_dim, 12, 10)
    logits = out.logits.reshape(4, C, 12, 10, 16)
    flat_target = target.reshape(4, 12, 10, 16)
    ce = F.cross_entropy(logits, flat_target)
    lovasz = lovasz_softmax(torch.softmax(logits, dim=1), flat_target)
    assert torch.allclose(losses["ce"], ce)
    assert torch.allclose(losses["loss"], ce + fusion.cfg.lovasz_weight * lovasz)
    assert fusion(bev, probs)[1] == {}


def test_untrained_fusion_is_the_gated_coarse_fusion() -> None:
    # The U-Net's head starts at zero, so the logits are skip_scale * F_p with
    # w = sigmoid(gate_init) everywhere.
    fusion = QualityFusion(PAPER_INPUTS, heights=16)
    bev, probs, _ = _inputs(b=1, f=1, seed=1)
    out, _ = fusion(bev, probs)
    vq = probs.argmax(dim=2)
    w = torch.sigmoid(torch.tensor(fusion.cfg.gate_init))
    expected = (1 - w) * F.one_hot(bev, C) + w * F.one_hot(vq, C)  # (B, F, X, Y, Z, C)
    expected = fusion.cfg.skip_scale * expected.permute(0, 1, 5, 2, 3, 4)
    assert torch.allclose(out.logits, expected)


def test_untrained_fusion_forecasts_the_bev_flow_labels() -> None:
    # The gate starts towards the BEV flow: before training, FSF-Net is BEV-Flow exactly.
    fusion = QualityFusion(PAPER_INPUTS, heights=16)
    bev, probs, _ = _inputs(b=2, f=3, seed=4)
    assert bool((bev != probs.argmax(dim=2)).float().mean() > 0.5)  # they mostly disagree
    assert torch.equal(fusion(bev, probs)[0].logits.argmax(dim=2), bev)


def test_every_parameter_gets_a_gradient() -> None:
    torch.manual_seed(0)
    fusion = QualityFusion(PAPER_INPUTS, heights=16)
    torch.nn.init.normal_(fusion.head.weight, std=0.1)  # open the U-Net path
    for param in (fusion.gate_pair, fusion.gate_confidence, fusion.rank_log_weight):
        torch.nn.init.normal_(param, std=0.5)
    bev, probs, target = _inputs(seed=2)
    _, losses = fusion(bev, probs, target)
    losses["loss"].backward()
    missing = [
        name
        for name, p in fusion.named_parameters()
        if p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0
    ]
    # The horizon bias of frames 2..7 is unused with two future frames; nothing else may be.
    assert missing == [], missing


def _with_random_gates(fusion: QualityFusion) -> QualityFusion:
    """``fusion`` with every gate table drawn from N(0, 1) (they start at zero)."""
    with torch.no_grad():
        for param in (fusion.gate_pair, fusion.gate_confidence, fusion.gate_height):
            param.normal_()
        assert fusion.gate_quality is not None
        fusion.gate_quality.normal_()
        fusion.gate_horizon.normal_()
    return fusion


def _plain_fusion_loss(
    fusion: QualityFusion,
    bev: torch.Tensor,
    probs: torch.Tensor,
    target: torch.Tensor,
    quality: torch.Tensor,
) -> torch.Tensor:
    """Eq. 8-12 written out plainly, one gather per parameter and a dense one-hot F_p^T,
    sharing only the fusion's modules (U-Net, head, embeddings) and class ranks."""
    b, f, c, x, y, z = probs.shape
    n = b * f
    p = probs.movedim(2, -1).reshape(n, x, y, z, c)
    lb, lv = bev.reshape(n, x, y, z), p.argmax(-1)
    frame = torch.arange(f).repeat(b)
    hz = frame[:, None, None, None].expand(n, x, y, z)
    k = torch.arange(z).expand(n, x, y, z)
    p_vq, p_bev = p.gather(-1, lv[..., None])[..., 0], p.gather(-1, lb[..., None])[..., 0]
    q = quality.reshape(n, -1, x, y).permute(0, 2, 3, 1)[:, :, :, None, :]  # (N, X, Y, 1, Q)
    assert fusion.gate_quality is not None

    def gate(cls: torch.Tensor, which: int) -> torch.Tensor:
        g = fusion.gate_pair[lb, lv, cls] + fusion.gate_confidence[cls, 0] * p_vq
        g = g + fusion.gate_confidence[cls, 1] * p_bev + fusion.gate_height[cls, k]
        g = g + fusion.gate_horizon[hz, cls] + (fusion.gate_quality[which][cls] * q).sum(-1)
        return torch.sigmoid(g + fusion.cfg.gate_init)

    alpha = fusion.class_weights(lv)[:, None, None, None, :]  # (N, 1, 1, 1, C)
    onehot_b, onehot_v = F.one_hot(lb, c).float(), F.one_hot(lv, c).float()
    fp = alpha * ((1 - gate(lb, 0))[..., None] * onehot_b + gate(lv, 1)[..., None] * onehot_v)
    voxel = fusion.embed_probs(p) + fusion.embed_bev(lb) + fusion.embed_vq(lv)
    voxel = voxel + fp @ fusion.embed_fused  # (N, X, Y, Z, D)
    folded = voxel.permute(0, 3, 4, 1, 2).reshape(n, -1, x, y)
    folded = torch.cat([folded, quality.reshape(n, -1, x, y)], dim=1)
    features = fusion.unet(folded, fusion.horizon_embed(frame))
    head = fusion.head(features).reshape(n, z, c, x, y).permute(0, 3, 4, 1, 2)
    rows = (head + fusion.skip_scale * fp).reshape(-1, c)
    labels = target.reshape(-1)
    lovasz = lovasz_softmax_flat(rows.softmax(1), labels)
    return F.cross_entropy(rows, labels) + fusion.cfg.lovasz_weight * lovasz


def test_every_gradient_matches_the_fusion_written_out_plainly() -> None:
    # The fusion's table lookups, the engine's coarse fusion and fused cross-entropy against
    # the equations done one gather at a time by autograd (trust maps on, Lovasz on all voxels).
    torch.manual_seed(2)
    cfg = dataclasses.replace(PAPER_INPUTS, quality_inputs=True, lovasz_voxels=None)
    fusion = _with_random_gates(QualityFusion(cfg, heights=16))
    with torch.no_grad():
        fusion.rank_log_weight.normal_(std=0.5)
        torch.nn.init.normal_(fusion.head.weight, std=0.1)
    bev, probs, target = _inputs(b=2, f=3, x=8, y=6, seed=9)
    quality = torch.rand(2, 3, 2, 8, 6, generator=torch.Generator().manual_seed(3))
    grads = []
    for plain in (False, True):
        fusion.zero_grad()
        if plain:
            loss = _plain_fusion_loss(fusion, bev, probs, target, quality)
        else:
            loss = fusion(bev, probs, target, quality=quality)[1]["loss"]
        loss.backward()
        grads.append(
            {name: p.grad.clone() for name, p in fusion.named_parameters() if p.grad is not None}
        )
    fast, plain_grads = grads
    assert fast.keys() == plain_grads.keys() and "gate_quality" in fast
    for name, grad in plain_grads.items():
        torch.testing.assert_close(fast[name], grad, rtol=1e-4, atol=1e-6, msg=name)


def test_the_engines_coarse_fusion_equals_torchs() -> None:
    # The CPU path (the engine, forward and backward) against the torch path CUDA runs.
    torch.manual_seed(4)
    cfg = dataclasses.replace(PAPER_INPUTS, quality_inputs=True)
    fusion = _with_random_gates(QualityFusion(cfg, heights=16))
    bev, probs, _ = _inputs(b=2, f=3, x=8, y=6, seed=5)
    n = 6
    probs = probs.movedim(2, -1).reshape(n, 8, 6, 16, C)
    bev = bev.reshape(n, 8, 6, 16)
    vq = probs.argmax(-1)
    horizon = torch.arange(3).repeat(2)
    trust = torch.rand(n, 2, 8, 6, generator=torch.Generator().manual_seed(6))
    alpha = (torch.rand(n, C) + 0.5).requires_grad_()
    gen = torch.Generator().manual_seed(7)  # upstream gradients, distinct per entry
    weight_fused = torch.randn(*probs.shape[:-1], 2, generator=gen)
    weight_part = torch.randn(*probs.shape[:-1], fusion.cfg.voxel_dim, generator=gen)
    results = []
    for coarse in (fusion._coarse_engine, fusion._coarse_torch):
        fusion.zero_grad()
        alpha.grad = None
        fused, part = coarse(probs, bev, vq, horizon, trust, alpha)
        ((fused * weight_fused).sum() + (part * weight_part).sum()).backward()
        grads = {n: p.grad.clone() for n, p in fusion.named_parameters() if p.grad is not None}
        assert alpha.grad is not None
        results.append((fused.detach(), part.detach(), alpha.grad.clone(), grads))
    engine, torch_path = results
    for a, b in zip(engine[:3], torch_path[:3], strict=True):
        torch.testing.assert_close(a, b)
    assert engine[3].keys() == torch_path[3].keys() and len(engine[3]) == 8
    for name, grad in torch_path[3].items():
        torch.testing.assert_close(engine[3][name], grad, rtol=1e-4, atol=1e-6, msg=name)


def test_gate_is_in_unit_interval_and_selects_by_label_pair() -> None:
    fusion = QualityFusion(PAPER_INPUTS, heights=16)
    with torch.no_grad():
        for param in (fusion.gate_pair, fusion.gate_confidence, fusion.gate_height):
            param.normal_(std=30.0)
    bev, probs, _ = _inputs(b=1, f=3, seed=3)
    b, f, c, x, y, z = probs.shape
    horizon = torch.arange(f).repeat(b)
    bev, vq = bev.reshape(-1, x, y, z), probs.argmax(2).reshape(-1, x, y, z)
    probs_last = probs.reshape(-1, c, x, y, z).movedim(1, -1)
    p_vq = probs_last.gather(-1, vq[..., None])[..., 0]
    p_bev = probs_last.gather(-1, bev[..., None])[..., 0]
    with torch.no_grad():  # the gate at the BEV label and at the VQ label
        gates = fusion.gates(bev, vq, horizon, p_vq, p_bev).unbind(-1)
    for w in gates:
        assert w.shape == (b * f, x, y, z)
        assert float(w.min()) >= 0.0
        assert float(w.max()) <= 1.0
        assert float(w.min()) < 0.01 and float(w.max()) > 0.99  # it can open and close
    # A pair (BEV 4, VQ 11) with a strongly positive gate on both classes picks VQ's label.
    pair_fusion = QualityFusion(PAPER_INPUTS, heights=16)
    with torch.no_grad():
        pair_fusion.gate_pair[4, 11] = 20.0
    bev_one = torch.full((1, 1, 2, 2, 16), 4)
    probs_one = F.one_hot(torch.full((1, 1, 2, 2, 16), 11), C).permute(0, 1, 5, 2, 3, 4).float()
    logits = pair_fusion(bev_one, probs_one)[0].logits
    assert bool((logits.argmax(dim=2) == 11).all())


def test_coarse_fusion_matches_a_per_voxel_loop() -> None:
    # With the U-Net's head at zero the logits are skip_scale * F_p^T (Eq. 8-10); rebuild
    # them voxel by voxel from the parameters with plain NumPy.
    torch.manual_seed(6)
    fusion = QualityFusion(PAPER_INPUTS, heights=16)
    with torch.no_grad():
        for param in (fusion.gate_pair, fusion.gate_confidence, fusion.gate_height):
            param.normal_()
        fusion.gate_horizon.normal_()
        fusion.rank_log_weight.normal_(std=0.5)
        fusion.skip_scale.fill_(2.5)
    bev, probs, _ = _inputs(b=1, f=2, x=2, y=3, seed=7)
    with torch.no_grad():
        logits = fusion(bev, probs)[0].logits.numpy()
    pair, conf = fusion.gate_pair.detach().numpy(), fusion.gate_confidence.detach().numpy()
    height, frame_bias = fusion.gate_height.detach().numpy(), fusion.gate_horizon.detach().numpy()
    theta = fusion.rank_log_weight.detach().numpy()
    p = probs.numpy()
    vq = p.argmax(axis=2)
    expected = np.zeros_like(logits)
    for f in range(2):
        counts = np.bincount(vq[0, f].ravel(), minlength=C)
        rank = np.empty(C, dtype=np.int64)
        rank[np.argsort(-counts, kind="stable")] = np.arange(C)
        alpha = np.exp(theta[rank])
        for i, j, k in np.ndindex(2, 3, 16):
            lb, lv = int(bev[0, f, i, j, k]), int(vq[0, f, i, j, k])
            for cls in range(C):
                gate = pair[lb, lv, cls] + conf[cls, 0] * p[0, f, lv, i, j, k]
                gate += conf[cls, 1] * p[0, f, lb, i, j, k] + height[cls, k] + frame_bias[f, cls]
                w = 1 / (1 + np.exp(-(gate + fusion.cfg.gate_init)))
                value = (1 - w) * (cls == lb) + w * (cls == lv)
                expected[0, f, cls, i, j, k] = 2.5 * alpha[cls] * value
    np.testing.assert_allclose(logits, expected, rtol=1e-5, atol=1e-5)


def test_class_weight_ranks_hand_computed() -> None:
    labels = torch.tensor([3, 3, 3, 3, 3, 17, 17, 17, 0, 0, 0, 5]).reshape(1, 3, 4)
    ranks = class_weight_ranks(labels)[0].tolist()
    # 3 (5 voxels) first; 0 and 17 (3 each) tie, the lower index first; then 5; then the
    # absent classes in index order.
    expected = {3: 0, 0: 1, 17: 2, 5: 3}
    absent = [c for c in range(C) if c not in expected]
    expected.update({c: 4 + i for i, c in enumerate(absent)})
    assert ranks == [expected[c] for c in range(C)]

    fusion = QualityFusion(PAPER_INPUTS, heights=16)
    with torch.no_grad():
        fusion.rank_log_weight.copy_(torch.arange(C) * 0.1)
    alpha = fusion.class_weights(labels.reshape(1, 3, 4, 1))[0]
    assert torch.allclose(alpha, torch.exp(torch.tensor([expected[c] * 0.1 for c in range(C)])))


def test_class_weight_ranks_match_a_stable_numpy_sort() -> None:
    rng = np.random.default_rng(4)
    labels = rng.choice([0, 4, 11, 13, 17], p=[0.1, 0.2, 0.2, 0.1, 0.4], size=(5, 6, 6, 4))
    ranks = class_weight_ranks(torch.from_numpy(labels)).numpy()
    for n in range(5):
        counts = np.bincount(labels[n].ravel(), minlength=C)
        order = np.argsort(-counts, kind="stable")  # most frequent first, ties by index
        expected = np.empty(C, dtype=np.int64)
        expected[order] = np.arange(C)
        np.testing.assert_array_equal(ranks[n], expected)


def test_fusion_learns_to_pick_the_right_input() -> None:
    # Ground truth follows VQ-Mamba where it is confident and BEV flow where it is not, so
    # neither input alone is right; the gate can tell them apart from the VQ probabilities.
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(5)
    shape = (1, 2, 8, 8, 16)
    bev = torch.randint(0, C, shape, generator=gen)
    vq = torch.randint(0, C, shape, generator=gen)
    confident = torch.rand(shape, generator=gen) < 0.5
    confidence = torch.where(confident, 0.9, 0.3)[:, :, None]
    probs = F.one_hot(vq, C).permute(0, 1, 5, 2, 3, 4) * confidence + (1 - confidence) / C
    target = torch.where(confident, vq, bev)
    fusion = QualityFusion(PAPER_INPUTS, heights=16)
    optimizer = torch.optim.Adam(fusion.parameters(), lr=0.1)
    for _ in range(15):
        optimizer.zero_grad()
        _, losses = fusion(bev, probs, target)
        losses["loss"].backward()
        optimizer.step()
    with torch.no_grad():
        predicted = fusion(bev, probs)[0].logits.argmax(dim=2)
    accuracy = float((predicted == target).float().mean())
    bev_accuracy = float((bev == target).float().mean())
    vq_accuracy = float((vq == target).float().mean())
    assert max(bev_accuracy, vq_accuracy) < 0.6
    assert accuracy > 0.97, (accuracy, bev_accuracy, vq_accuracy)


def test_bad_inputs_are_refused() -> None:
    fusion = QualityFusion(PAPER_INPUTS, heights=16)
    bev, probs, target = _inputs(b=1, f=1, x=4, y=4)
    with pytest.raises(InputError, match="vq_probs"):
        fusion(bev, probs[:, :, :17])
    with pytest.raises(InputError, match="bev_labels"):
        fusion(bev[..., :8], probs)
    with pytest.raises(InputError, match="bev_labels"):
        fusion(bev.float(), probs)
    with pytest.raises(InputError, match="heights"):
        fusion(bev[..., :8], probs[..., :8])
    with pytest.raises(InputError, match="target"):
        fusion(bev, probs, target[..., :3, :])
    with pytest.raises(InputError, match="channels"):
        QualityFusion(FusionConfig(channels=(8, 16)), heights=16)


def test_no_vq_ablation_reads_nothing_of_the_vq_forecast() -> None:
    torch.manual_seed(3)
    fusion = QualityFusion(PAPER_INPUTS, heights=16)
    fusion.cfg = dataclasses.replace(PAPER_INPUTS, vq_input=False)
    with torch.no_grad():
        torch.nn.init.normal_(fusion.head.weight, std=0.1)  # a trained-looking head
    bev, probs, _ = _inputs()
    _, other, _ = _inputs(seed=1)
    with torch.no_grad():
        a = fusion(bev, probs)[0].logits
        b = fusion(bev, other)[0].logits
    torch.testing.assert_close(a, b)
    fusion.cfg = PAPER_INPUTS  # with VQ-Mamba's input, the same weights differ
    with torch.no_grad():
        assert not torch.allclose(fusion(bev, probs)[0].logits, fusion(bev, other)[0].logits)


def test_trust_maps_enter_the_gate_by_class_and_start_switched_off() -> None:
    cfg = dataclasses.replace(PAPER_INPUTS, quality_inputs=True)
    fusion = QualityFusion(cfg, heights=16)
    bev, probs, _ = _inputs(b=1, f=2, seed=4)
    low, high = torch.zeros(1, 2, 2, 12, 10), torch.ones(1, 2, 2, 12, 10)
    # untrained: the gate weights of the maps are zero and the U-Net's head is zero
    start = fusion(bev, probs, quality=low)[0].logits
    torch.testing.assert_close(start, fusion(bev, probs, quality=high)[0].logits)
    # BEV says 4, VQ says 11 everywhere; trust map 0 weighs the VQ label of class 11 by +20
    bev_one = torch.full((1, 2, 12, 10, 16), 4)
    probs_one = F.one_hot(torch.full((1, 2, 12, 10, 16), 11), C).permute(0, 1, 5, 2, 3, 4)
    with torch.no_grad():
        fusion.gate_quality[1, 11, 0] = 20.0
    band = low.clone()
    band[:, :, 0, :, :5] = 1.0  # trusted where map 0 is 1: the first 5 columns of y
    labels = fusion(bev_one, probs_one.float(), quality=band)[0].logits.argmax(dim=2)
    assert bool((labels[..., :5, :] == 11).all()) and bool((labels[..., 5:, :] == 4).all())
    with pytest.raises(InputError, match="needs quality maps"):
        fusion(bev, probs)
    with pytest.raises(InputError, match="quality_inputs is off"):
        QualityFusion(PAPER_INPUTS, heights=16)(bev, probs, quality=low)


def test_an_untrusted_window_keeps_bev_flow_where_it_saw_inside_the_grid() -> None:
    cfg = dataclasses.replace(PAPER_INPUTS, quality_inputs=True, trust_floor=0.9)
    fusion = QualityFusion(cfg, heights=16).eval()
    shape = (3, 2, 12, 10, 16)  # three windows of two future frames
    bev_one = torch.full(shape, 4)  # BEV says car, VQ says road, confidently
    probs_one = F.one_hot(torch.full(shape, 11), C).permute(0, 1, 5, 2, 3, 4).float()
    with torch.no_grad():
        fusion.gate_pair[4, 11] = 20.0  # the gate trusts VQ-Mamba for this pair
    quality = torch.ones(3, 2, 2, 12, 10)
    quality[:, :, 0, :, :3] = 0.0  # the band entering the grid: three columns of y
    quality[1, :, 1] = 0.8  # window 1: the tokenizer reconstructs 0.8 of the covered columns
    # window 2: its second frame sees nothing inside the grid (a fast ego) and reconstructs
    # nothing there, but the window is judged on what its frames saw together: trusted
    quality[2, 1] = 0.0
    with torch.no_grad():
        labels = fusion(bev_one, probs_one, quality=quality)[0].logits.argmax(dim=2)
    assert bool((labels[[0, 2]] == 11).all())  # trusted windows: the gate's choice
    assert bool((labels[1, :, :, 3:] == 4).all())  # window 1, covered: BEV flow's label
    assert bool((labels[1, :, :, :3] == 11).all())  # window 1, band: still the fusion's
    fill = torch.full(shape, 13)  # e.g. the last frame's own columns there
    with torch.no_grad():
        out = fusion(bev_one, probs_one, quality=quality, band_fill=fill)[0]
    labels = out.logits.argmax(dim=2)
    assert bool((labels[1, :, :, :3] == 13).all())  # window 1, band: the fill given
    assert bool((labels[1, :, :, 3:] == 4).all()) and bool((labels[[0, 2]] == 11).all())
    with torch.no_grad():  # training sees every window as it is
        trained = fusion.train()(bev_one, probs_one, quality=quality)[0].logits
    assert bool((trained.argmax(dim=2) == 11).all())
    with pytest.raises(InputError, match=r"trust_floor needs fusion\.quality_inputs"):
        dataclasses.replace(PAPER_INPUTS, trust_floor=0.5)
    with pytest.raises(InputError, match=r"trust_floor_margin needs fusion\.quality_inputs"):
        dataclasses.replace(PAPER_INPUTS, trust_floor_margin=0.01)
    with pytest.raises(InputError, match=r"trust_floor_margin must be in \[0, 1\]"):
        dataclasses.replace(PAPER_INPUTS, quality_inputs=True, trust_floor_margin=-0.1)


def test_a_windows_reconstruction_is_the_mean_over_the_columns_its_frames_saw() -> None:
    quality = torch.zeros(2, 2, 2, 2, 2)  # two windows of two frames, 2 x 2 columns
    quality[0, 0, 0, 0] = 1.0  # window 0, frame 0: the first row of columns seen
    quality[0, 0, 1] = torch.tensor([[0.9, 0.7], [0.1, 0.1]])
    quality[0, 1, 0, 1, 1] = 1.0  # frame 1: one column seen
    quality[0, 1, 1, 1, 1] = 0.5
    quality[1, :, 1] = 0.3  # window 1 reconstructs, but its warp saw no column
    recon, seen = window_reconstruction(quality)
    torch.testing.assert_close(recon, torch.tensor([(0.9 + 0.7 + 0.5) / 3, 0.0]))
    assert seen.tolist() == [True, False]
