"""Planning head: output shape, the extrapolation it starts at, gradients, and that it learns."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from fsfnet.errors import InputError
from fsfnet.models.planning import (
    PlanningConfig,
    PlanningHead,
    constant_acceleration,
    constant_velocity,
)
from fsfnet.planning_metrics import constant_acceleration as numpy_constant_acceleration

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _head(seed: int = 0) -> PlanningHead:
    torch.manual_seed(seed)
    return PlanningHead(PlanningConfig.tiny(), feature_dim=16)


def _straight_history(b: int, speed: float = 2.0) -> torch.Tensor:
    """(B, 4, 2): the ego drove along x at ``speed`` m per frame, ending at the origin."""
    steps = torch.arange(-3, 1, dtype=torch.float32) * speed
    return torch.stack([steps, torch.zeros(4)], dim=-1).expand(b, 4, 2).clone()


def test_untrained_head_is_its_extrapolation() -> None:
    head = _head()
    assert head.cfg.extrapolation == "constant-acceleration"
    features = torch.randn(2, 3, head.feature_dim, 8, 8)
    traj, losses = head(features, _straight_history(2))
    assert traj.shape == (2, 3, 2)
    assert losses == {}
    expected = torch.tensor([[2.0, 0.0], [4.0, 0.0], [6.0, 0.0]]).expand(2, 3, 2)
    assert torch.allclose(traj, expected)  # no acceleration: constant velocity
    # A curved history: the last displacement (1, 1) repeats from the last position (0, 0).
    history = torch.tensor([[[-3.0, -0.5], [-2.0, -0.5], [-1.0, -1.0], [0.0, 0.0]]])
    assert torch.allclose(constant_velocity(history, 2), torch.tensor([[[1.0, 1.0], [2.0, 2.0]]]))
    # its change from the step before, (1, 1) - (1, -0.5) = (0, 1.5), keeps adding:
    # displacements (1, 2.5) then (1, 4)
    by_hand = torch.tensor([[[1.0, 2.5], [2.0, 6.5]]])
    assert torch.allclose(constant_acceleration(history, 2), by_hand)
    assert torch.allclose(head(features[:1], history)[0][:, :2], by_hand)
    np.testing.assert_allclose(numpy_constant_acceleration(history.numpy(), 2), by_hand.numpy())
    cv_head = PlanningHead(
        dataclasses.replace(head.cfg, extrapolation="constant-velocity"), head.feature_dim
    )
    assert torch.allclose(cv_head(features[:1], history)[0][:, :2], constant_velocity(history, 2))
    with pytest.raises(InputError, match="extrapolation"):
        PlanningHead(dataclasses.replace(head.cfg, extrapolation="magic"), head.feature_dim)


def test_an_ego_standing_still_keeps_standing() -> None:
    head = _head()
    assert head.cfg.correction_speed == 0.5
    torch.nn.init.normal_(head.out.weight, std=0.1)
    torch.nn.init.normal_(head.out.bias, std=0.1)  # a trained-looking offset
    features = torch.randn(3, 2, head.feature_dim, 8, 8)
    history = torch.cat(
        [_straight_history(1, 0.0), _straight_history(1, 0.25), _straight_history(1, 2.0)]
    )
    traj, _ = head(features, history)
    base = constant_acceleration(history, 2)
    assert torch.allclose(traj[0], base[0])  # still: no correction
    free = PlanningHead(dataclasses.replace(head.cfg, correction_speed=0.0), head.feature_dim)
    free.load_state_dict(head.state_dict())
    full, _ = free(features, history)
    assert not torch.allclose(full[0], base[0])  # the offset the gate removes
    torch.testing.assert_close(traj[1] - base[1], 0.5 * (full[1] - base[1]))  # 0.25 of 0.5 m
    torch.testing.assert_close(traj[2], full[2])  # at speed: the whole correction


def test_loss_and_gradients_reach_features_and_every_parameter() -> None:
    head = _head(1)
    torch.nn.init.normal_(head.out.weight, std=0.1)  # open the path through the decoder
    features = torch.randn(2, 4, head.feature_dim, 6, 6, requires_grad=True)
    target = torch.randn(2, 4, 2)
    traj, losses = head(features, _straight_history(2), target)
    expected = ((traj - target) ** 2).sum(-1).mean()
    assert torch.allclose(losses["loss"], expected)
    assert torch.allclose(losses["l2"], ((traj - target) ** 2).sum(-1).sqrt().mean())
    losses["loss"].backward()
    assert features.grad is not None and features.grad.abs().sum() > 0
    silent = [
        name
        for name, p in head.named_parameters()
        if p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0
    ]
    # Embeddings of horizons / history steps beyond 4 are unused here; their rows get zero
    # gradient but the tables as a whole do get one.
    assert silent == [], silent


def test_loss_decreases_when_the_scene_decides_the_turn() -> None:
    # Same history, but the feature maps say "turn left" or "turn right": constant velocity
    # cannot fit this, the head must read the scene through cross-attention.
    head = _head(2)
    gen = torch.Generator().manual_seed(3)
    b, f = 8, 3
    turn = torch.where(torch.arange(b) % 2 == 0, 1.0, -1.0)  # +1 left, -1 right
    features = torch.randn(b, f, head.feature_dim, 6, 6, generator=gen) * 0.1
    features[:, :, 0] += turn[:, None, None, None]
    ahead = torch.arange(1, f + 1, dtype=torch.float32) * 2.0
    target = torch.stack([ahead.expand(b, f), turn[:, None] * 0.5 * ahead**2 / 2.0], dim=-1)
    history = _straight_history(b)
    optimizer = torch.optim.Adam(head.parameters(), lr=1e-2)
    first = None
    for _ in range(25):
        optimizer.zero_grad()
        _, losses = head(features, history, target)
        losses["loss"].backward()
        optimizer.step()
        first = float(losses["loss"].detach()) if first is None else first
    with torch.no_grad():
        final = float(head(features, history, target)[1]["loss"])
    assert first is not None and first > 1.0
    assert final < 0.05 * first, (first, final)


def test_bad_inputs_are_refused() -> None:
    head = _head()
    features = torch.randn(1, 2, head.feature_dim, 4, 4)
    with pytest.raises(InputError, match="features"):
        head(features[:, :, :3], _straight_history(1))
    with pytest.raises(InputError, match="history_traj"):
        head(features, torch.zeros(1, 4, 3))
    with pytest.raises(InputError, match="history_traj"):
        head(features, torch.zeros(1, 0, 2))
    with pytest.raises(InputError, match="target_traj"):
        head(features, _straight_history(1), torch.zeros(1, 3, 2))
    with pytest.raises(InputError, match="horizons"):
        head(torch.randn(1, 9, head.feature_dim, 4, 4), _straight_history(1))
