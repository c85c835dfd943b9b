"""Quality Fusion (paper Section 3.4): gated coarse fusion, class weights, U-Net fine fusion.

Inputs are the two coarse forecasts of the same future frames: the BEV-flow labels and the
VQ-Mamba class probabilities. Every future frame is fused on its own (frames are folded into
the batch), so the module works for any number of future frames up to ``cfg.horizons``.

1. Gated coarse fusion (Eq. 8): ``F_p = (1 - w) * onehot(bev) + w * onehot(argmax(vq))`` with
   a learned gate ``w`` in [0, 1] per voxel and class. The gate is predicted from both inputs
   at that voxel: a table over the (BEV label, VQ label) pair, VQ-Mamba's probability of
   either label (its confidence), a bias per height slot and a bias per future horizon.
   The pair says which source to trust for which disagreement ("BEV says free, VQ says car"),
   the confidence and the height say how much, and the horizon lets the gate lean away from
   the warp as it ages. Spatial context is left to the U-Net.
2. Class weights (Eq. 9-10): the classes are sorted by how often the VQ-Mamba forecast of the
   frame predicts them; the weight of a class is a learned value for its rank,
   ``alpha[i] = exp(theta[rank(i)])`` (``theta`` starts at 0, so alpha starts at 1). The paper
   says the weights come from "sorting" the counts but not in which direction, so the
   direction is learned. Counts come from an arg-max, so alpha depends on the ranks only
   through indexing and is differentiable in ``theta``. ``F_p^T = alpha * F_p``.
3. U-Net fine fusion (Eq. 11): each voxel gets a small embedding of ``F_p^T``, both one-hot
   forecasts and the VQ probabilities; the heights are folded into channels of a 2D map
   ``(Z * voxel_dim, X, Y)``; a U-Net with four stride-2 downsamplings and skip connections
   outputs ``Z * 18`` channels, unfolded into per-voxel logits. The logits are
   ``skip_scale * F_p^T + U-Net(...)`` with the U-Net's last layer zero at the start, so
   training starts from the gated coarse fusion and the U-Net learns corrections.

With ``quality_inputs`` (beyond the paper) two trust maps of each future frame enter as well:
where the BEV-flow warp saw inside the grid (it knows nothing of the band entering the grid)
and how well the tokenizer reconstructs the warped last frame at that column. They add
``gate_quality[label] . q`` to either gate and two channels to the U-Net's input.

Loss (Eq. 12): cross-entropy + ``lovasz_weight`` * Lovasz-softmax.

Glossary: b batch, f future frame, n = b * f, c classes (18), x y z grid, d channels.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from fsfnet import _bevflow
from fsfnet.errors import InputError
from fsfnet.labels import NUM_LABELS
from fsfnet.losses import cross_entropy, lovasz_softmax_flat, sample_rows
from fsfnet.models.row_ops import argmax_last


@dataclass
class FusionConfig:
    voxel_dim: int = 8  # per-voxel embedding width before folding (OccWorld folds 16 x 8)
    # U-Net widths per level; level 0 is full resolution, then four stride-2 downsamplings
    channels: tuple[int, ...] = (32, 64, 128, 256, 256)
    horizons: int = 8  # most future frames supported (per-horizon gate bias and embedding)
    # Initial gate logit, added to the learned ones: -2 gives w = 0.12, so the untrained
    # fusion is the BEV-flow forecast exactly (its label keeps 0.88 of the vote wherever the two
    # disagree) and VQ-Mamba has to earn its weight; 0 gives w = 0.5 (no preference).
    gate_init: float = -2.0
    skip_scale: float = 4.0  # initial scale of the coarse fusion used as logits
    lovasz_weight: float = 1.0  # lambda of Eq. 12 (OccWorld weighs Lovasz 1 : CE 1)
    lovasz_voxels: int | None = None  # Lovasz on this many random voxels (None: all; sorting
    # 18 x 2.56 M voxels per sample is most of the loss's cost on a CPU)
    # False: the "no-vq" ablation, the fusion trained and run with VQ-Mamba's forecast
    # replaced by a constant (uniform) one, so a table can show what VQ-Mamba brings beyond a
    # U-Net that refines the BEV flow.
    vq_input: bool = True
    # Beyond the paper: the fusion also reads two trust maps per future frame and column
    # (``VQMamba.forecast_with_quality``: where the BEV-flow warp saw inside the grid, and how
    # well the tokenizer reconstructs the warped last frame there), in its gate (a learned
    # weight per class and map, zero at the start) and as two more U-Net input channels.
    # False: the paper's inputs only.
    quality_inputs: bool = False
    # The motion model of the BEV-flow input (``bevflow.forecast``'s ``motion``):
    # "last-pair" is the paper's single homography; "instances" also carries every moving
    # object of a movable class by its own motion; "constant-velocity" the robust ego model.
    bev_motion: str = "last-pair"
    # What the BEV-flow input holds in the band entering the grid (``bevflow.forecast``'s
    # ``edge``): "free" (the paper: a warp knows nothing there) or "extend" (beyond the
    # paper: the static voxels of the nearest edge column, the scene taken to go on).
    bev_edge: str = "free"
    # Beyond the paper, with quality_inputs: a window whose covered columns (over all its
    # future frames) the tokenizer reconstructs worse than this on average (trust map 1, the
    # share of a column's voxels coded and decoded right) is a world VQ-Mamba cannot code, so
    # it cannot forecast it either: there the fusion keeps BEV flow's label in every covered
    # column, and FSFNet.forecast fills the band entering the grid (which BEV flow cannot
    # know) with the last frame's own columns there, Copy-Paste's guess, not a learned one.
    # At inference (eval mode) only: training sees every window. 0: off.
    trust_floor: float = 0.0
    # With a margin, the fusion stage sets trust_floor before it trains, to the lowest
    # training window's reconstruction less the margin (the world the model was trained on
    # is one it codes; a user's data may code better or worse than the synthetic town). The
    # checkpoint's config records the floor it set. None: trust_floor as given.
    trust_floor_margin: float | None = None

    def __post_init__(self) -> None:
        if len(self.channels) != 5:
            raise InputError(f"fusion.channels must hold 5 widths, got {self.channels!r}")
        if not 0 <= self.trust_floor <= 1:
            raise InputError(f"fusion.trust_floor must be in [0, 1], got {self.trust_floor}")
        if self.trust_floor > 0 and not self.quality_inputs:
            raise InputError("fusion.trust_floor needs fusion.quality_inputs (the trust maps)")
        if self.trust_floor_margin is not None:
            if not 0 <= self.trust_floor_margin <= 1:
                raise InputError(
                    f"fusion.trust_floor_margin must be in [0, 1], got {self.trust_floor_margin}"
                )
            if not self.quality_inputs:
                raise InputError("fusion.trust_floor_margin needs fusion.quality_inputs")
        if self.bev_edge not in BEV_EDGES:
            raise InputError(f"fusion.bev_edge must be one of {BEV_EDGES}, got {self.bev_edge!r}")
        if self.bev_motion not in BEV_MOTIONS:
            raise InputError(
                f"fusion.bev_motion must be one of {BEV_MOTIONS}, got {self.bev_motion!r}"
            )

    @classmethod
    def paper(cls) -> FusionConfig:
        return cls()

    @classmethod
    def tiny(cls) -> FusionConfig:
        # skip_scale 1: the BEV label leads by under one logit at the start, so the ~100
        # steps of a CPU run can move the U-Net's corrections past it (at 4 they could not)
        # quality_inputs and trust_floor: the fusion on worlds it was not trained on (README)
        # bev_motion "instances": with the ego motion of the past poses, the movers are most
        # of what the single homography gets wrong at Next-1 (benchmarks/bench_headroom.py);
        # the demo trains the paper's "last-pair" beside it with --ablation
        return cls(
            voxel_dim=4,
            channels=(16, 24, 32, 48, 64),
            skip_scale=1.0,
            lovasz_voxels=32_768,
            bev_motion="instances",
            bev_edge="extend",
            quality_inputs=True,
            # the floor the demo's training world calibrates to (its lowest window 0.896 less
            # the margin), the value a model built without training starts with
            trust_floor=0.885,
            trust_floor_margin=0.01,
        )


def window_reconstruction(quality: Tensor) -> tuple[Tensor, Tensor]:
    """Per window of trust maps ``quality`` (B, F, 2, X, Y): the mean reconstruction (map 1)
    over the columns the BEV-flow warp saw (map 0 > 0.5) of all its frames, 0 where it saw
    none, and whether it saw any; (B,) each."""
    covered = quality[:, :, 0] > 0.5  # (B, F, X, Y)
    seen = covered.sum((1, 2, 3))
    recon = (quality[:, :, 1] * covered).sum((1, 2, 3)) / seen.clamp(min=1)
    return recon, seen > 0


BEV_MOTIONS = ("last-pair", "constant-velocity", "instances")
BEV_EDGES = ("free", "extend")
QUALITY_MAPS = 2  # trust maps per future frame: BEV-flow coverage, tokenizer reconstruction
UNTRUSTED_LOGIT = 30.0  # the BEV label's logit where the fusion keeps BEV flow (trust_floor)


@dataclass
class FusionOutput:
    logits: Tensor  # (B, F, 18, X, Y, Z)
    features: Tensor  # (B, F, channels[0], X, Y): full-resolution decoder features


def class_weight_ranks(labels: Tensor, num_classes: int = NUM_LABELS) -> Tensor:
    """Rank of every class by its voxel count in ``labels`` (N, ...) -> int64 (N, C).

    Rank 0 is the most frequent class; ties go to the lower class index first, so the ranks
    of a row are a permutation of ``0..C-1``.
    """
    n = labels.shape[0]
    counts = torch.zeros(n, num_classes, dtype=torch.int64, device=labels.device)
    counts.scatter_add_(1, labels.reshape(n, -1), torch.ones_like(labels.reshape(n, -1)))
    index = torch.arange(num_classes, device=labels.device)
    other, this = counts[:, None, :], counts[:, :, None]  # (N, C, 1) against (N, 1, C)
    before = (other > this) | ((other == this) & (index[None, None, :] < index[None, :, None]))
    return before.sum(dim=2)


class _ConvBlock(nn.Module):
    """Two 3x3 convolutions with GroupNorm and SiLU; the first may downsample by 2."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1),
            nn.GroupNorm(_groups(c_out), c_out),
            nn.SiLU(),
            nn.Conv2d(c_out, c_out, 3, padding=1),
            nn.GroupNorm(_groups(c_out), c_out),
            nn.SiLU(),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.layers(x)


class _EngineCoarseFusion(torch.autograd.Function):
    """``QualityFusion._coarse_torch`` by the engine: the constant inputs (probabilities,
    labels, horizons, trust columns, gate_init) first, then the four tables it is
    differentiable in (gate table, class weights, pair embeddings, embed_fused)."""

    @staticmethod
    def forward(
        ctx: Any,
        probs: Tensor,
        bev: Tensor,
        vq: Tensor,
        horizon: Tensor,
        trust: Tensor,
        gate_init: float,
        gate_table: Tensor,
        alpha: Tensor,
        pair: Tensor,
        embed: Tensor,
    ) -> tuple[Tensor, Tensor]:
        tensors = (probs, bev, vq, horizon, trust, gate_table, alpha, pair, embed)
        ctx.save_for_backward(*tensors)  # autograd then refuses them changed in place
        ctx.gate_init = float(gate_init)
        p, b, v, h, q, g, a, pr, e = (_engine_array(t) for t in tensors)
        fused, part, gates = _bevflow.fusion_forward_voxels(
            p, b, v, h, q, g, a, pr, e, gate_init=ctx.gate_init, threads=torch.get_num_threads()
        )
        ctx.gates = gates
        return torch.from_numpy(fused), torch.from_numpy(part)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad_fused: Tensor, grad_part: Tensor) -> tuple[Tensor | None, ...]:
        p, b, v, h, q, g, a, pr, e = (_engine_array(t) for t in ctx.saved_tensors)
        grads = _bevflow.fusion_backward_voxels(
            p,
            b,
            v,
            h,
            q,
            g,
            a,
            pr,
            e,
            gate_init=ctx.gate_init,
            gates=ctx.gates,
            grad_fused=_engine_array(grad_fused),
            grad_embedding=_engine_array(grad_part),
            threads=torch.get_num_threads(),
        )
        return (None,) * 6 + tuple(torch.from_numpy(g) for g in grads)


def _engine_runs(probs: Tensor, trust: Tensor | None) -> bool:
    """Whether the coarse fusion runs in the engine: on a CPU, where neither the
    probabilities nor the trust maps need a gradient (the engine differentiates the tables
    only; both come from frozen stages today)."""
    wants_grad = torch.is_grad_enabled() and (
        probs.requires_grad or (trust is not None and trust.requires_grad)
    )
    return probs.device.type == "cpu" and not wants_grad


def _engine_array(t: Tensor) -> Any:
    """A CPU tensor as the engine reads it: C-ordered float32 or int64 numpy (torch makes the
    copy where one is needed, some times faster than the engine's element-wise one)."""
    t = t.detach().contiguous()
    if t.dtype.is_floating_point:
        t = t.float()
    elif t.dtype != torch.int64:
        t = t.long()
    return t.numpy()


def _groups(channels: int) -> int:
    for groups in (8, 4, 2):
        if channels % groups == 0:
            return groups
    return 1


class UNet2D(nn.Module):
    """U-Net over a 2D map: len(channels) - 1 stride-2 downsamplings, skips, same-size output.

    Returns the full-resolution decoder features ``(N, channels[0], H, W)``; any H, W work
    (upsampling goes to the exact size of the skip).
    """

    def __init__(self, c_in: int, channels: tuple[int, ...]) -> None:
        super().__init__()
        self.stem = _ConvBlock(c_in, channels[0])
        self.down = nn.ModuleList(
            _ConvBlock(a, b, stride=2) for a, b in itertools.pairwise(channels)
        )
        self.up = nn.ModuleList(_ConvBlock(b + a, a) for a, b in itertools.pairwise(channels))

    def forward(self, x: Tensor, level0_bias: Tensor | None = None) -> Tensor:
        x = self.stem(x)
        if level0_bias is not None:
            x = x + level0_bias[:, :, None, None]
        skips = [x]
        for block in self.down:
            x = block(x)
            skips.append(x)
        skips.pop()
        for block in reversed(self.up):
            skip = skips.pop()
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([x, skip], dim=1))
        return x


class QualityFusion(nn.Module):
    """Quality Fusion of a BEV-flow forecast and a VQ-Mamba forecast (see the module doc)."""

    def __init__(self, cfg: FusionConfig, heights: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.heights = heights  # Z of the grid; heights are folded into the U-Net's channels
        c, z, d = NUM_LABELS, heights, cfg.voxel_dim
        # Gate logit of class k at a voxel with labels (BEV b, VQ v): pair[b, v, k]
        # + confidence[k] . (p_vq(v), p_vq(b)) + height[k, z] + horizon[f, k] (all start at 0).
        self.gate_pair = nn.Parameter(torch.zeros(c, c, c))
        self.gate_confidence = nn.Parameter(torch.zeros(c, 2))
        self.gate_height = nn.Parameter(torch.zeros(c, z))
        self.gate_horizon = nn.Parameter(torch.zeros(cfg.horizons, c))
        # Class weights: one learned log-weight per frequency rank.
        self.rank_log_weight = nn.Parameter(torch.zeros(c))
        self.skip_scale = nn.Parameter(torch.tensor(float(cfg.skip_scale)))
        # Per-voxel embedding of [F_p^T, onehot(bev), onehot(vq), vq probs] -> voxel_dim; the
        # one-hot parts are table lookups (F_p^T is non-zero at two classes at most).
        self.embed_fused = nn.Parameter(torch.randn(c, d) / c**0.5)
        self.embed_bev = nn.Embedding(c, d)
        self.embed_vq = nn.Embedding(c, d)
        self.embed_probs = nn.Linear(c, d)
        self.horizon_embed = nn.Embedding(cfg.horizons, cfg.channels[0])
        quality = QUALITY_MAPS if cfg.quality_inputs else 0
        # gate weight of each trust map for the class at the BEV label, at the VQ label
        self.gate_quality = nn.Parameter(torch.zeros(2, c, quality)) if quality else None
        self.unet = UNet2D(z * d + quality, cfg.channels)
        self.head = nn.Conv2d(cfg.channels[0], z * c, 1)
        nn.init.zeros_(self.head.weight)
        assert self.head.bias is not None
        nn.init.zeros_(self.head.bias)

    @property
    def feature_dim(self) -> int:
        """Channels of :attr:`FusionOutput.features`."""
        return self.cfg.channels[0]

    def _gate_table(self, frames: int, z: int) -> Tensor:
        """Every gate parameter a voxel reads, by (horizon, height, BEV label, VQ label), as
        one table (F * Z * C * C, 2 * G): for the gate at the BEV label and at the VQ label,
        the weights of the voxel's G gate features ``[1, p_vq(v), p_vq(b), q_1 .. q_Q]``
        (:meth:`_gate_features`): one row lookup per voxel instead of a dozen gathers of one
        to four floats (the engine reads the same table, shaped (F, Z, C, C, 2, G))."""
        c = NUM_LABELS
        label = torch.arange(c, device=self.gate_pair.device)
        b_idx, v_idx = label[:, None], label[None, :]  # the (BEV, VQ) pair as (C, C) grids
        height = self.gate_height.t()[None, :, :]  # (1, Z, C)
        frame = self.gate_horizon[:frames, None, :]  # (F, 1, C)
        at_bev = self.gate_pair[b_idx, v_idx, b_idx] + (height + frame)[..., :, None]
        at_vq = self.gate_pair[b_idx, v_idx, v_idx] + (height + frame)[..., None, :]
        bev_weights = [self.gate_confidence[:, None, :].expand(c, c, 2)]  # of the BEV class
        vq_weights = [self.gate_confidence[None, :, :].expand(c, c, 2)]  # of the VQ class
        if self.gate_quality is not None:
            q = self.gate_quality.shape[-1]
            bev_weights.append(self.gate_quality[0][:, None, :].expand(c, c, q))
            vq_weights.append(self.gate_quality[1][None, :, :].expand(c, c, q))
        per_pair = torch.stack([torch.cat(bev_weights, -1), torch.cat(vq_weights, -1)], dim=2)
        constant = torch.stack([at_bev, at_vq], dim=-1)[..., None]  # (F, Z, C, C, 2, 1)
        table = torch.cat([constant, per_pair.expand(frames, z, -1, -1, -1, -1)], dim=-1)
        return table.reshape(frames * z * c * c, -1)  # (F * Z * C_bev * C_vq, 2 * G)

    @staticmethod
    def _gate_features(p_vq: Tensor, p_bev: Tensor, trust: Tensor | None) -> Tensor:
        """A voxel's gate features (N, X, Y, Z, G): ``[1, p_vq(v), p_vq(b)]`` and, with the
        trust maps ``trust`` (N, Q, X, Y), its column's ``q_1 .. q_Q``."""
        parts = [torch.ones_like(p_vq)[..., None], p_vq[..., None], p_bev[..., None]]
        if trust is not None:
            z = p_vq.shape[-1]
            q = trust.permute(0, 2, 3, 1)[:, :, :, None, :]  # (N, X, Y, 1, Q)
            parts.append(q.expand(*q.shape[:3], z, q.shape[-1]))
        return torch.cat(parts, dim=-1)

    def gates(
        self,
        bev: Tensor,
        vq: Tensor,
        horizon: Tensor,
        p_vq: Tensor,
        p_bev: Tensor,
        trust: Tensor | None = None,
    ) -> Tensor:
        """The gate ``w`` (N, X, Y, Z, 2) at the BEV label and at the VQ label of every voxel
        of labels ``bev``, ``vq`` (N, X, Y, Z) at future frame ``horizon`` (N,), from VQ-Mamba's
        probability of either label and the trust maps (N, Q, X, Y) when the fusion reads
        them."""
        c, z = NUM_LABELS, bev.shape[-1]
        frames = int(horizon.max()) + 1
        slot = horizon[:, None, None, None] * z + torch.arange(z, device=bev.device)
        index = (slot * c + bev) * c + vq  # (N, X, Y, Z)
        rows = F.embedding(index, self._gate_table(frames, z))
        rows = rows.unflatten(-1, (2, -1))  # (N, X, Y, Z, 2, G)
        features = self._gate_features(p_vq, p_bev, trust)[..., None, :]  # (N, X, Y, Z, 1, G)
        return torch.sigmoid((rows * features).sum(-1) + self.cfg.gate_init)

    def _pair_table(self) -> Tensor:
        """``embed_bev(b) + embed_vq(v)`` of every label pair, (C_bev, C_vq, D)."""
        return self.embed_bev.weight[:, None, :] + self.embed_vq.weight[None, :, :]

    def _coarse_torch(
        self,
        probs: Tensor,
        bev: Tensor,
        vq: Tensor,
        horizon: Tensor,
        trust: Tensor | None,
        alpha: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """The coarse fusion of every voxel (N, X, Y, Z) in torch: ``F_p^T`` at the BEV and
        the VQ label (Eq. 8, 10), ``(N, X, Y, Z, 2)``, and the voxel embedding but for its
        ``embed_probs`` term, ``embed_bev(b) + embed_vq(v) + F_p^T @ embed_fused`` (N, X, Y,
        Z, D). ``alpha`` (N, C) are the class weights."""
        c = NUM_LABELS
        labels = torch.stack([bev, vq], dim=-1)
        p_bev, p_vq = probs.gather(-1, labels).unbind(-1)  # at (bev, vq)
        w = self.gates(bev, vq, horizon, p_vq, p_bev, trust)  # (N, X, Y, Z, 2)
        alpha_at = alpha.gather(1, labels.reshape(alpha.shape[0], -1)).view_as(w)
        fused = alpha_at * torch.stack([1 - w[..., 0], w[..., 1]], -1)  # (N, X, Y, Z, 2)
        fused_bev, fused_vq = fused.unbind(-1)
        pair_table = self._pair_table()
        part = F.embedding(bev * c + vq, pair_table.flatten(0, 1))
        part = part.addcmul_(F.embedding(bev, self.embed_fused), fused_bev[..., None])
        return fused, part.addcmul_(F.embedding(vq, self.embed_fused), fused_vq[..., None])

    def _coarse_engine(
        self,
        probs: Tensor,
        bev: Tensor,
        vq: Tensor,
        horizon: Tensor,
        trust: Tensor | None,
        alpha: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """:meth:`_coarse_torch` in one pass of the engine per voxel, forward and backward
        (``_bevflow.fusion_forward_voxels``): on a CPU the two dozen torch operations over
        half a million voxels it replaces cost most of the fusion's time."""
        n, x, y, z, c = probs.shape
        frames = int(horizon.max()) + 1
        gate_table = self._gate_table(frames, z).reshape(frames, z, c, c, 2, -1)
        if trust is None:
            columns = probs.new_zeros(n, x * y, 0)
        else:
            columns = trust.permute(0, 2, 3, 1).reshape(n, x * y, -1)  # (N, X * Y, Q)
        pair_table = self._pair_table()
        fused, part = _EngineCoarseFusion.apply(
            probs.reshape(n, x * y, z, c),
            bev.reshape(n, x * y, z),
            vq.reshape(n, x * y, z),
            horizon,
            columns,
            self.cfg.gate_init,
            gate_table,
            alpha,
            pair_table,
            self.embed_fused,
        )
        return fused.view(n, x, y, z, 2), part.view(n, x, y, z, -1)

    def class_weights(self, vq: Tensor) -> Tensor:
        """Weights alpha (N, C) of Eq. 9 from the VQ-Mamba labels (N, X, Y, Z)."""
        return torch.exp(self.rank_log_weight)[class_weight_ranks(vq)]

    def forward(
        self,
        bev_labels: Tensor,
        vq_probs: Tensor,
        target: Tensor | None = None,
        mask: Tensor | None = None,
        quality: Tensor | None = None,
        band_fill: Tensor | None = None,
    ) -> tuple[FusionOutput, dict[str, Tensor]]:
        """Fuse ``bev_labels`` (B, F, X, Y, Z) with ``vq_probs`` (B, F, 18, X, Y, Z).

        ``target`` (B, F, X, Y, Z), when given, yields the losses ``ce``, ``lovasz`` and
        their weighted sum ``loss``; ``mask`` (bool, like ``target``) restricts them to some
        voxels (e.g. ``mask_camera`` for the Occ3D protocol). ``quality`` (B, F, 2, X, Y),
        the trust maps, is required with ``cfg.quality_inputs`` and refused without.
        ``band_fill`` (B, F, X, Y, Z), labels for the band entering the grid of a frame below
        ``cfg.trust_floor`` (at inference), e.g. the last frame's own columns there.
        """
        self._check(bev_labels, vq_probs, target)
        self._check_quality(quality, vq_probs)
        if not self.cfg.vq_input:
            vq_probs = torch.full_like(vq_probs, 1.0 / NUM_LABELS)
        if mask is not None and (target is None or mask.shape != target.shape):
            raise InputError("mask needs a target and must have the target's shape")
        b, f, c, x, y, z = vq_probs.shape
        n = b * f
        # Everything per voxel and class runs channels-last (N, X, Y, Z, C): arg-max, gathers
        # and the loss then read contiguous rows of 18 (free when vq_probs is a channels-last
        # view, as the tokenizer's decoder gives it).
        probs = vq_probs.movedim(2, -1).reshape(n, x, y, z, c).float()
        bev = bev_labels.reshape(n, x, y, z).long()
        vq = argmax_last(probs)  # VQ-Mamba's label, (N, X, Y, Z)
        horizon = torch.arange(f, device=probs.device).repeat(b)  # (N,)
        labels = torch.stack([bev, vq], dim=-1)  # (N, X, Y, Z, 2): the two labels
        trust = None if quality is None else quality.reshape(n, -1, x, y).float()  # (N, Q, X, Y)
        alpha = self.class_weights(vq)  # (N, C)
        coarse = self._coarse_engine if _engine_runs(probs, trust) else self._coarse_torch
        fused, pair_part = coarse(probs, bev, vq, horizon, trust, alpha)
        voxel = self.embed_probs(probs) + pair_part  # (N, X, Y, Z, D)
        folded = voxel.permute(0, 3, 4, 1, 2).reshape(n, -1, x, y)  # (N, Z * D, X, Y)
        if trust is not None:
            folded = torch.cat([folded, trust], dim=1)  # (N, Z * D + Q, X, Y)
        features = self.unet(folded, self.horizon_embed(horizon))  # (N, D0, X, Y)
        # The 1x1 head as a matmul on channels-last features: its (Z * C) outputs land as
        # contiguous (Z, C) rows per column, i.e. channels-last logits without a transpose.
        columns = features.permute(0, 2, 3, 1).reshape(n * x * y, -1)  # (N X Y, D0)
        bias = cast(Tensor, self.head.bias)  # a Conv2d with a bias (__init__)
        head = torch.addmm(bias, columns, self.head.weight.flatten(1).t()).float()
        # + skip_scale F_p^T at the two labels of every voxel, in place: the head's matmul
        # keeps no output for its backward, and the scatter goes into the (N X Y, Z * C)
        # tensor itself (into a view of it, autograd would copy the whole tensor back)
        slots = labels + c * torch.arange(z, device=labels.device)[:, None]  # (N, X, Y, Z, 2)
        head.scatter_add_(
            1, slots.reshape(n * x * y, -1), (self.skip_scale * fused).reshape(n * x * y, -1)
        )
        logits = head.view(n, x, y, z, c)  # float32 under autocast too
        if trust is not None and self.cfg.trust_floor > 0 and not self.training:
            logits = self._keep_bev_where_untrusted(logits, bev, trust, band_fill, f)

        output = FusionOutput(
            logits=logits.reshape(b, f, x, y, z, c).permute(0, 1, 5, 2, 3, 4),  # a view
            features=features.reshape(b, f, -1, x, y),
        )
        if target is None:
            return output, {}
        target = target.reshape(n, x, y, z)
        mask = None if mask is None else mask.reshape(n, x, y, z)
        return output, fusion_loss(logits.permute(0, 4, 1, 2, 3), target, self.cfg, mask)

    def _keep_bev_where_untrusted(
        self, logits: Tensor, bev: Tensor, trust: Tensor, band_fill: Tensor | None, frames: int
    ) -> Tensor:
        """``logits (N, X, Y, Z, C)``, N = windows x ``frames``, with BEV flow's label forced
        in the covered columns of every frame of a window whose mean reconstruction over the
        covered columns of all its frames is below ``cfg.trust_floor``, and ``band_fill``'s
        (B, F, X, Y, Z), when given, in the rest of such a window's frames. (One world, one
        verdict: a late frame of a fast window covers a sliver at the grid's edge, or
        nothing, and would be judged on that alone.)"""
        covered = trust[:, 0] > 0.5  # (N, X, Y), N = windows x frames
        recon, _ = window_reconstruction(trust.reshape(-1, frames, *trust.shape[1:]))  # (B,)
        untrusted = (recon < self.cfg.trust_floor).repeat_interleave(frames)[:, None, None]
        if not bool(untrusted.any()):
            return logits
        if band_fill is None:
            labels, keep = bev, untrusted & covered
        else:  # (B, F, X, Y, Z) as given: reshaped (a copy of an expanded view) only here
            fill = band_fill.reshape(bev.shape).long()
            labels, keep = torch.where(covered[..., None], bev, fill), untrusted.expand_as(covered)
        forced = torch.zeros_like(logits).scatter_(-1, labels[..., None], UNTRUSTED_LOGIT)
        return torch.where(keep[..., None, None], forced, logits)

    def _check_quality(self, quality: Tensor | None, probs: Tensor) -> None:
        if not self.cfg.quality_inputs:
            if quality is not None:
                raise InputError("quality maps given, but fusion.quality_inputs is off")
            return
        b, f, _, x, y, _ = probs.shape
        expected = (b, f, QUALITY_MAPS, x, y)
        if quality is None or tuple(quality.shape) != expected:
            shape = None if quality is None else tuple(quality.shape)
            raise InputError(f"fusion.quality_inputs needs quality maps {expected}, got {shape}")

    def _check(self, bev: Tensor, probs: Tensor, target: Tensor | None) -> None:
        if probs.ndim != 6 or probs.shape[2] != NUM_LABELS:
            raise InputError(
                f"vq_probs must have shape (B, F, {NUM_LABELS}, X, Y, Z), got {tuple(probs.shape)}"
            )
        b, f, _, x, y, z = probs.shape
        if tuple(bev.shape) != (b, f, x, y, z):
            raise InputError(
                f"bev_labels must have shape {(b, f, x, y, z)} to match vq_probs, "
                f"got {tuple(bev.shape)}"
            )
        if bev.dtype.is_floating_point or bev.dtype == torch.bool:
            raise InputError(f"bev_labels must be an integer tensor, got {bev.dtype}")
        if z != self.heights:
            raise InputError(f"the grid must have Z = the fusion's heights {self.heights}, got {z}")
        if f > self.cfg.horizons:
            raise InputError(f"at most fusion.horizons = {self.cfg.horizons} frames, got {f}")
        if target is not None and tuple(target.shape) != (b, f, x, y, z):
            raise InputError(f"target must have shape {(b, f, x, y, z)}, got {tuple(target.shape)}")


def fusion_loss(
    logits: Tensor, target: Tensor, cfg: FusionConfig, mask: Tensor | None = None
) -> dict[str, Tensor]:
    """Eq. 12 on logits (N, C, ...) and labels (N, ...): ``ce + cfg.lovasz_weight * lovasz``.

    ``mask`` (bool, like ``target``, True = counted) limits both terms to some voxels. The
    Lovasz term draws ``cfg.lovasz_voxels`` voxels before its softmax (all when None).
    Channels-last logits (a permuted view, as :class:`QualityFusion` gives) cost no copy.
    """
    target = target.long()
    rows = logits.movedim(1, -1).reshape(-1, logits.shape[1])  # (M, C)
    labels = target.reshape(-1)
    if mask is not None:
        keep = mask.reshape(-1).bool()
        rows, labels = rows[keep], labels[keep]
    if labels.numel() == 0:
        zero = logits.sum() * 0.0
        return {"loss": zero, "ce": zero.detach(), "lovasz": zero.detach()}
    pick = None
    if cfg.lovasz_voxels is not None and labels.numel() > cfg.lovasz_voxels:
        pick = sample_rows(labels.numel(), cfg.lovasz_voxels, labels.device)
    ce, sample = cross_entropy(rows, labels, pick=pick)
    if sample is not None:
        rows, labels = sample, labels[pick]
    lovasz = lovasz_softmax_flat(rows.float().softmax(1), labels)
    return {"loss": ce + cfg.lovasz_weight * lovasz, "ce": ce.detach(), "lovasz": lovasz.detach()}
