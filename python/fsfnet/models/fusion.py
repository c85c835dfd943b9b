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

Loss (Eq. 12): cross-entropy + ``lovasz_weight`` * Lovasz-softmax.

Glossary: b batch, f future frame, n = b * f, c classes (18), x y z grid, d channels.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fsfnet.errors import InputError
from fsfnet.labels import NUM_LABELS
from fsfnet.losses import cross_entropy, lovasz_softmax


@dataclass
class FusionConfig:
    heights: int = 16  # Z of the grid; heights are folded into the U-Net's channels
    voxel_dim: int = 8  # per-voxel embedding width before folding (OccWorld folds 16 x 8)
    # U-Net widths per level; level 0 is full resolution, then four stride-2 downsamplings
    channels: tuple[int, ...] = (32, 64, 128, 256, 256)
    horizons: int = 8  # most future frames supported (per-horizon gate bias and embedding)
    gate_init: float = 0.0  # initial gate logit: 0 gives w = 0.5 (no preference)
    skip_scale: float = 4.0  # initial scale of the coarse fusion used as logits
    lovasz_weight: float = 1.0  # lambda of Eq. 12 (OccWorld weighs Lovasz 1 : CE 1)
    lovasz_voxels: int | None = None  # Lovasz on this many random voxels (None: all; sorting
    # 18 x 2.56 M voxels per sample is most of the loss's cost on a CPU)

    @classmethod
    def paper(cls) -> FusionConfig:
        return cls()

    @classmethod
    def tiny(cls) -> FusionConfig:
        return cls(voxel_dim=4, channels=(16, 24, 32, 48, 64), lovasz_voxels=100_000)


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

    def __init__(self, cfg: FusionConfig) -> None:
        super().__init__()
        if len(cfg.channels) != 5:
            raise InputError(f"fusion.channels must hold 5 widths, got {cfg.channels!r}")
        self.cfg = cfg
        c, z, d = NUM_LABELS, cfg.heights, cfg.voxel_dim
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
        self.unet = UNet2D(z * d, cfg.channels)
        self.head = nn.Conv2d(cfg.channels[0], z * c, 1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)  # type: ignore[arg-type]

    @property
    def feature_dim(self) -> int:
        """Channels of :attr:`FusionOutput.features`."""
        return self.cfg.channels[0]

    def gate(
        self, bev: Tensor, vq: Tensor, probs: Tensor, horizon: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Gate ``w`` in [0, 1] at the BEV label and at the VQ label, (N, X, Y, Z) each.

        ``bev``, ``vq``: labels (N, X, Y, Z); ``probs``: VQ probabilities (N, C, X, Y, Z);
        ``horizon``: future-frame index (N,). Only these two classes of ``w`` enter Eq. 8.
        """
        p_vq = probs.gather(1, vq[:, None])[:, 0]
        p_bev = probs.gather(1, bev[:, None])[:, 0]
        height = torch.arange(bev.shape[-1], device=bev.device)
        frame = horizon[:, None, None, None]

        def at(k: Tensor) -> Tensor:
            logit = (
                self.gate_pair[bev, vq, k]
                + self.gate_confidence[k, 0] * p_vq
                + self.gate_confidence[k, 1] * p_bev
                + self.gate_height[k, height]
                + self.gate_horizon[frame, k]
            )
            return torch.sigmoid(logit + self.cfg.gate_init)

        return at(bev), at(vq)

    def class_weights(self, vq: Tensor) -> Tensor:
        """Weights alpha (N, C) of Eq. 9 from the VQ-Mamba labels (N, X, Y, Z)."""
        return torch.exp(self.rank_log_weight)[class_weight_ranks(vq)]

    def forward(
        self,
        bev_labels: Tensor,
        vq_probs: Tensor,
        target: Tensor | None = None,
        mask: Tensor | None = None,
    ) -> tuple[FusionOutput, dict[str, Tensor]]:
        """Fuse ``bev_labels`` (B, F, X, Y, Z) with ``vq_probs`` (B, F, 18, X, Y, Z).

        ``target`` (B, F, X, Y, Z), when given, yields the losses ``ce``, ``lovasz`` and
        their weighted sum ``loss``; ``mask`` (bool, like ``target``) restricts them to some
        voxels (e.g. ``mask_camera`` for the Occ3D protocol).
        """
        self._check(bev_labels, vq_probs, target)
        if mask is not None and (target is None or mask.shape != target.shape):
            raise InputError("mask needs a target and must have the target's shape")
        b, f, c, x, y, z = vq_probs.shape
        n = b * f
        probs = vq_probs.reshape(n, c, x, y, z).float()
        bev = bev_labels.reshape(n, x, y, z).long()
        vq = probs.argmax(dim=1)  # (N, X, Y, Z)
        horizon = torch.arange(f, device=probs.device).repeat(b)  # (N,)

        # F_p^T = alpha * ((1 - w) onehot(bev) + w onehot(vq)) (Eq. 8, 10), kept as its values
        # at the two labels; where they agree the two values add up at the same class.
        w_bev, w_vq = self.gate(bev, vq, probs, horizon)
        alpha = self.class_weights(vq)  # (N, C)
        fused_bev = alpha.gather(1, bev.reshape(n, -1)).view_as(bev) * (1 - w_bev)
        fused_vq = alpha.gather(1, vq.reshape(n, -1)).view_as(vq) * w_vq

        voxel = (
            self.embed_fused[bev] * fused_bev[..., None]
            + self.embed_fused[vq] * fused_vq[..., None]
            + self.embed_bev(bev)
            + self.embed_vq(vq)
            + torch.einsum("dc,ncxyz->nxyzd", self.embed_probs.weight, probs)
            + self.embed_probs.bias
        )  # (N, X, Y, Z, D)
        folded = voxel.permute(0, 3, 4, 1, 2).reshape(n, -1, x, y)  # (N, Z * D, X, Y)
        features = self.unet(folded, self.horizon_embed(horizon))  # (N, D0, X, Y)
        residual = self.head(features).reshape(n, z, c, x, y).permute(0, 2, 3, 4, 1)
        logits = residual.scatter_add(1, bev[:, None], (self.skip_scale * fused_bev)[:, None])
        logits = logits.scatter_add(1, vq[:, None], (self.skip_scale * fused_vq)[:, None])

        output = FusionOutput(
            logits=logits.reshape(b, f, c, x, y, z),
            features=features.reshape(b, f, -1, x, y),
        )
        if target is None:
            return output, {}
        target = target.reshape(n, x, y, z)
        mask = None if mask is None else mask.reshape(n, x, y, z)
        return output, fusion_loss(logits, target, self.cfg, mask)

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
        if z != self.cfg.heights:
            raise InputError(f"the grid must have fusion.heights = {self.cfg.heights}, got Z={z}")
        if f > self.cfg.horizons:
            raise InputError(f"at most fusion.horizons = {self.cfg.horizons} frames, got {f}")
        if target is not None and tuple(target.shape) != (b, f, x, y, z):
            raise InputError(f"target must have shape {(b, f, x, y, z)}, got {tuple(target.shape)}")


def fusion_loss(
    logits: Tensor, target: Tensor, cfg: FusionConfig, mask: Tensor | None = None
) -> dict[str, Tensor]:
    """Eq. 12 on logits (N, C, ...) and labels (N, ...): ``ce + cfg.lovasz_weight * lovasz``.

    ``mask`` (bool, like ``target``, True = counted) limits both terms to some voxels.
    """
    target = target.long()
    ce = cross_entropy(logits, target, mask=mask)
    probs = torch.softmax(logits, dim=1)
    lovasz = lovasz_softmax(probs, target, mask=mask, max_voxels=cfg.lovasz_voxels)
    return {"loss": ce + cfg.lovasz_weight * lovasz, "ce": ce.detach(), "lovasz": lovasz.detach()}
