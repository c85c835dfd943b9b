"""Planning head: the ego's future xy positions from the fused forecast (paper Tables 6-7).

One query per future frame attends (cross-attention) to tokens of the fused forecast
features, average-pooled to ``pool x pool`` per future frame, and to one token per history
step of the ego motion. The head predicts a correction to an extrapolation of the history,
constant acceleration by default (``extrapolation``; its output layer starts at zero, so an
untrained head is that baseline). Trajectories are cumulative positions in metres in the ego
frame of the last history frame (docs/internals.md); the loss is the mean squared L2
distance per future step.

Glossary: b batch, f future frame, h history frame, d model width, p pooled tokens per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fsfnet.errors import InputError


@dataclass
class PlanningConfig:
    d_model: int = 128
    heads: int = 4
    layers: int = 2  # decoder layers: self-attention over queries, cross-attention, MLP
    pool: int = 8  # each future frame's feature map is pooled to pool x pool tokens
    horizons: int = 8  # most future frames supported (one learned query each)
    max_history: int = 8  # most history frames supported (one learned step embedding each)
    position_scale: float = 10.0  # metres per unit when positions enter the network
    # The extrapolation the head corrects (its untrained output): "constant-acceleration"
    # (the last displacement and its last change kept; half the L2 of constant velocity on
    # the synthetic drives, which brake and accelerate; both presets) or "constant-velocity"
    # (the default of the field, so that a checkpoint written before it existed reads as
    # what it was trained with).
    extrapolation: str = "constant-velocity"
    # The head's correction is scaled by min(1, speed / this) with speed the last history
    # displacement (metres per frame): an ego standing still keeps standing unless its
    # extrapolation moves it, where an unscaled head added a learned offset of 10-20 cm that
    # turned the ego box across the lane (both presets: 0.5 m per frame, 1 m/s). 0: off.
    correction_speed: float = 0.0

    def __post_init__(self) -> None:
        if self.extrapolation not in EXTRAPOLATIONS:
            raise InputError(
                f"planning.extrapolation must be one of {tuple(EXTRAPOLATIONS)}, "
                f"got {self.extrapolation!r}"
            )

    @classmethod
    def paper(cls) -> PlanningConfig:
        return cls(extrapolation="constant-acceleration", correction_speed=0.5)

    @classmethod
    def tiny(cls) -> PlanningConfig:
        return cls(
            d_model=64,
            heads=4,
            layers=1,
            pool=4,
            extrapolation="constant-acceleration",
            correction_speed=0.5,
        )


def constant_velocity(history_traj: Tensor, steps: int) -> Tensor:
    """(B, steps, 2): the last history position moved on by the last step's displacement."""
    last = history_traj[:, -1]
    if history_traj.shape[1] < 2:
        velocity = torch.zeros_like(last)
    else:
        velocity = last - history_traj[:, -2]
    ahead = torch.arange(1, steps + 1, dtype=history_traj.dtype, device=history_traj.device)
    return last[:, None] + ahead[None, :, None] * velocity[:, None]


def constant_acceleration(history_traj: Tensor, steps: int) -> Tensor:
    """(B, steps, 2): step k at ``p + k v + a k (k + 1) / 2``, ``v`` the last displacement and
    ``a`` its last change (constant velocity with fewer than 3 positions)."""
    if history_traj.shape[1] < 3:
        return constant_velocity(history_traj, steps)
    velocity = history_traj[:, -1] - history_traj[:, -2]
    acceleration = velocity - (history_traj[:, -2] - history_traj[:, -3])
    ahead = torch.arange(1, steps + 1, dtype=history_traj.dtype, device=history_traj.device)
    k = ahead[None, :, None]
    moved = k * velocity[:, None] + 0.5 * k * (k + 1) * acceleration[:, None]
    return history_traj[:, -1][:, None] + moved


EXTRAPOLATIONS = {
    "constant-velocity": constant_velocity,
    "constant-acceleration": constant_acceleration,
}


def _ego_state(history_traj: Tensor) -> Tensor:
    """(B, 6): last displacement, its change (acceleration) and the mean displacement."""
    b, h = history_traj.shape[:2]
    zero = history_traj.new_zeros(b, 2)
    moves = torch.diff(history_traj, dim=1)  # (B, H - 1, 2)
    velocity = moves[:, -1] if h >= 2 else zero
    acceleration = moves[:, -1] - moves[:, -2] if h >= 3 else zero
    mean = moves.mean(dim=1) if h >= 2 else zero
    return torch.cat([velocity, acceleration, mean], dim=-1)


class _DecoderLayer(nn.Module):
    """Pre-norm transformer decoder layer without dropout."""

    def __init__(self, d: int, heads: int) -> None:
        super().__init__()
        self.norm_self = nn.LayerNorm(d)
        self.self_attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.norm_cross = nn.LayerNorm(d)
        self.norm_memory = nn.LayerNorm(d)
        self.cross_attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.norm_mlp = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))

    def forward(self, queries: Tensor, memory: Tensor) -> Tensor:
        q = self.norm_self(queries)
        queries = queries + self.self_attn(q, q, q, need_weights=False)[0]
        q, m = self.norm_cross(queries), self.norm_memory(memory)
        queries = queries + self.cross_attn(q, m, m, need_weights=False)[0]
        return queries + self.mlp(self.norm_mlp(queries))


class PlanningHead(nn.Module):
    """Ego trajectory ``(B, F, 2)`` from fused features (``feature_dim`` channels, the
    fusion's ``channels[0]``) and the history trajectory."""

    def __init__(self, cfg: PlanningConfig, feature_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.feature_dim = feature_dim
        d = cfg.d_model
        self.scene_proj = nn.Linear(feature_dim, d)
        self.scene_pos = nn.Parameter(torch.randn(cfg.pool * cfg.pool, d) * 0.02)
        self.frame_embed = nn.Embedding(cfg.horizons, d)
        self.history_proj = nn.Linear(4, d)  # (position, displacement) per history step
        self.history_embed = nn.Embedding(cfg.max_history, d)  # index 0 = last history frame
        self.ego_proj = nn.Sequential(nn.Linear(6, d), nn.GELU(), nn.Linear(d, d))
        self.queries = nn.Embedding(cfg.horizons, d)
        self.layers = nn.ModuleList(_DecoderLayer(d, cfg.heads) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(d)
        self.out = nn.Linear(d, 2)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(
        self, features: Tensor, history_traj: Tensor, target_traj: Tensor | None = None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """``features`` (B, F, C, X, Y), ``history_traj`` (B, H, 2) -> ``traj`` (B, F, 2).

        ``target_traj`` (B, F, 2), when given, yields ``loss`` (mean squared distance, m^2)
        and ``l2`` (mean distance in metres, for logs).
        """
        self._check(features, history_traj, target_traj)
        b, f, c, x, y = features.shape
        # float32 under autocast too: half precision rounds metre-scale positions to 6-12 cm
        features, history_traj = features.float(), history_traj.float()
        scale = self.cfg.position_scale

        pooled = F.adaptive_avg_pool2d(features.reshape(b * f, c, x, y), self.cfg.pool)
        scene = self.scene_proj(pooled.flatten(2).transpose(1, 2))  # (B * F, P, D)
        scene = scene + self.scene_pos
        scene = scene.reshape(b, f, -1, scene.shape[-1]) + self.frame_embed.weight[:f, None]
        scene = scene.reshape(b, -1, scene.shape[-1])  # (B, F * P, D)

        h = history_traj.shape[1]
        steps = torch.diff(history_traj, dim=1, prepend=history_traj[:, :1])  # (B, H, 2)
        history = self.history_proj(torch.cat([history_traj, steps], dim=-1) / scale)
        history = history + self.history_embed.weight[:h].flip(0)  # (B, H, D)

        queries = (
            self.queries.weight[:f][None] + self.ego_proj(_ego_state(history_traj) / scale)[:, None]
        )  # (B, F, D)

        memory = torch.cat([scene, history], dim=1)
        for layer in self.layers:
            queries = layer(queries, memory)
        base = self.extrapolation(history_traj, f)
        correction = self.out(self.norm(queries)) * scale  # (B, F, 2)
        if self.cfg.correction_speed > 0 and h >= 2:
            speed = (history_traj[:, -1] - history_traj[:, -2]).norm(dim=-1)  # (B,)
            correction = (
                correction * (speed / self.cfg.correction_speed).clamp(max=1.0)[:, None, None]
            )
        traj = base + correction

        if target_traj is None:
            return traj, {}
        squared = ((traj - target_traj.to(traj.dtype)) ** 2).sum(dim=-1)  # (B, F)
        return traj, {"loss": squared.mean(), "l2": squared.detach().sqrt().mean()}

    def extrapolation(self, history_traj: Tensor, steps: int) -> Tensor:
        """(B, steps, 2): the extrapolation of ``history_traj`` (B, H, 2) the head corrects
        (``cfg.extrapolation``), the untrained head's output."""
        return EXTRAPOLATIONS[self.cfg.extrapolation](history_traj.float(), steps)

    def _check(self, features: Tensor, history: Tensor, target: Tensor | None) -> None:
        cfg = self.cfg
        if features.ndim != 5 or features.shape[2] != self.feature_dim:
            raise InputError(
                f"features must have shape (B, F, {self.feature_dim}, X, Y), "
                f"got {tuple(features.shape)}"
            )
        b, f = features.shape[:2]
        if f > cfg.horizons:
            raise InputError(f"at most planning.horizons = {cfg.horizons} frames, got {f}")
        if history.ndim != 3 or history.shape[0] != b or history.shape[2] != 2:
            raise InputError(
                f"history_traj must have shape ({b}, H, 2), got {tuple(history.shape)}"
            )
        if not 1 <= history.shape[1] <= cfg.max_history:
            raise InputError(
                f"history_traj must hold 1..{cfg.max_history} frames, got {history.shape[1]}"
            )
        if target is not None and tuple(target.shape) != (b, f, 2):
            raise InputError(f"target_traj must have shape {(b, f, 2)}, got {tuple(target.shape)}")
