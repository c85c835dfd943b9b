"""VQ-Mamba tokenizer (stage 1, paper Sec. 3.3 and Eq. 5): occupancy frames <-> code maps.

Dimension letters: ``b`` batch, ``t`` frames, ``x y z`` grid, ``e`` class-embedding width,
``c`` channels, ``h w`` latent map (``x / 4``, ``y / 4``), ``k`` labels.

Encoder: class embedding per voxel, the ``z`` heights folded into ``z * e`` channels of a 2D
map, a conv encoder with 2x downsamplings, then a causal temporal Mamba across the frames at
every latent position (before the codebook), then the vector quantizer. Decoder: convs with
2x upsamplings back to ``z * e`` channels; the logits of each height slot are dot products
with the class-embedding table (as OccWorld; ``class_head="conv"``: a 1x1 conv to ``z * 18``
logits instead), plus a per-label prior, an optional per-(height, label) bias, all scaled by
``logit_gain`` (a reparametrisation that speeds up short CPU trainings; see the tiny preset).

The temporal Mamba is causal over ``t``: the codes of frame ``t`` depend on frames ``<= t``
only. So encoding ``history + future`` as one sequence gives the history the same codes as
encoding the history alone, and the future frames the codes they get in context; these are
the predictor's targets (see :class:`fsfnet.models.predictor.VQMamba`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from fsfnet.errors import InputError
from fsfnet.labels import (
    NUM_LABELS,
    OCC3D_FREE_FRACTION,
    OCC3D_OCCUPIED_FRACTION,
    OCC3D_OCCUPIED_PERCENT,
)
from fsfnet.losses import cross_entropy, lovasz_softmax_flat
from fsfnet.models.mamba import ResidualMamba
from fsfnet.models.quantizer import VectorQuantizer
from fsfnet.models.table_lookup import lookup

# Voxel share of each label in Occ3D-nuScenes; the logits start at their log, so training
# starts at the prior.
OCC3D_LABEL_SHARE: tuple[float, ...] = (
    *(OCC3D_OCCUPIED_FRACTION * p / 100 for p in OCC3D_OCCUPIED_PERCENT),
    OCC3D_FREE_FRACTION,
)


@dataclass
class TokenizerConfig:
    class_dim: int = 8  # per-voxel class embedding (OccWorld: 8 -> 16 x 8 = 128 channels)
    # Widths at full, 1/2, 1/4 resolution: len - 1 downsamplings (3 -> 4x, 200 -> 50).
    channels: tuple[int, ...] = (64, 128, 256)
    res_blocks: int = 1  # residual blocks per resolution, encoder and decoder
    in_kernel: int = 3  # kernel of the full-resolution convs (1 makes them per-column)
    code_dim: int = 128  # codebook width (paper: 512 x 128)
    num_codes: int = 512
    temporal_mamba: bool = True  # False: the "w/o temporal Mamba" ablation (plain VQ-VAE)
    temporal_layers: int = 1  # residual Mamba layers across frames
    d_state: int = 16
    ema: bool = True  # EMA codebook updates (else codebook loss)
    ema_decay: float = 0.99
    commitment: float = 0.25
    dead_threshold: float = 1.0  # restart codes whose EMA usage count falls below this
    ce_weight: float = 10.0  # OccWorld's loss weights: CE x 10, Lovasz x 1, VQ x 1
    lovasz_weight: float = 1.0
    vq_weight: float = 1.0
    lovasz_voxels: int | None = None  # Lovasz on a random subset of voxels (None: all)
    # Output head: "table" (OccWorld: each height slot's z * e features dotted with the class
    # embedding table) or "conv" (a 1x1 conv to z * 18 logits: per-height-slot logits).
    class_head: str = "table"
    # Class-balanced CE: label c of a batch weighs (share_c)^-ce_balance, normalised to a
    # voxel mean of 1 (0: plain CE; 0.5: inverse square-root frequency).
    ce_balance: float = 0.0
    # A learned bias per (height slot, label) besides the per-label prior: the ground, say,
    # lives at a few heights only, which a per-label bias cannot say.
    height_bias: bool = False
    # The head's logits (and the height bias) are ``logit_gain`` x what the layers compute:
    # > 1 lets an Adam step move a logit by that much more, so confident logits (several
    # nats) are reached in tens of steps, not hundreds.
    logit_gain: float = 1.0
    # Zero-initialised output projections of the temporal Mamba: it starts as the identity
    # (residual), so the untrained SSM does not scramble the encoder's features.
    temporal_zero_init: bool = False
    # Beyond the paper: every token's code depends on its own columns (and, through the
    # temporal Mamba, on the same token's earlier frames) only: the encoder's convs see no
    # neighbouring token (1x1 kernels, 2x2 stride-2 downsamplings) and normalise each
    # position over its channels, not over the frame (GroupNorm mixes the whole map into every
    # code). Identical columns then get identical codes, whatever surrounds them; the decoder
    # keeps its 3x3 convs (and ``in_kernel``, which the encoder then does not read). False:
    # the conv encoder of OccWorld.
    local_codes: bool = False
    kmeans_init: int = 0  # Lloyd iterations on the first training batch to seed the codebook
    # Training mode only: each batch is cut to one random (train_crop x train_crop) window
    # (same place in every frame) before encoding; a conv encoder learns the same from
    # windows, at a fraction of the cost. None: whole frames.
    train_crop: int | None = None
    scan_method: str = "auto"  # selective-scan form; "auto" picks by device

    def __post_init__(self) -> None:
        if any(c % 8 for c in self.channels) or not self.channels:
            raise InputError(f"tokenizer channels must be multiples of 8, got {self.channels}")
        if self.class_head not in CLASS_HEADS:
            raise InputError(f"class_head must be one of {CLASS_HEADS}, got {self.class_head!r}")

    @classmethod
    def paper(cls) -> TokenizerConfig:
        return cls()

    @classmethod
    def tiny(cls) -> TokenizerConfig:
        """Trains on 2 CPU cores in minutes (200 x 200 x 16 frames)."""
        return cls(
            channels=(16, 32, 64),
            in_kernel=1,
            code_dim=32,
            d_state=8,
            # sorting the Lovasz errors was a fifth of a step at 50 000 voxels; at 16 384 the
            # demo's tokenizer runs 1.2x the steps and reconstructs better in the same time
            lovasz_voxels=16_384,
            # measured (benchmarks/bench_tokenizer_quality.py): 32 x 32 windows run 4x the
            # steps of 64 x 64 ones at the same quality per step; the logit gain and height
            # bias reach confident logits in tens of steps
            train_crop=32,
            height_bias=True,
            logit_gain=10.0,
            temporal_zero_init=True,
            # measured on the demo's data (600 tokenizer steps each): identical 4 x 4 columns
            # keep their code 79 % of the time from the aligned last frame to the future
            # frame (conv encoder: 30 %), reconstruction is better (80.3 / 48.5 against
            # 78.9 / 45.4 IoU / mIoU), and the predictor's code accuracy leaves the copy's
            # (0.24 against 0.15 after 400 steps; conv: 0.115 against 0.119)
            local_codes=True,
        )

    @property
    def downsample(self) -> int:
        return 2 ** (len(self.channels) - 1)


class Tokenizer(nn.Module):
    """Frames ``(b, t, x, y, z)`` int64 <-> codes ``(b, t, h, w)``; see the module docstring."""

    def __init__(self, cfg: TokenizerConfig, height: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.height = height  # Z of the grid; folded into channels
        self.embed = nn.Embedding(NUM_LABELS, cfg.class_dim)
        self.class_bias = nn.Parameter(torch.tensor(OCC3D_LABEL_SHARE).log())
        self.height_bias = nn.Parameter(torch.zeros(height, NUM_LABELS))
        self.height_bias.requires_grad_(cfg.height_bias)
        folded = height * cfg.class_dim
        self.encoder = _Encoder(folded, cfg)
        layers = [
            ResidualMamba(cfg.code_dim, d_state=cfg.d_state, scan_method=cfg.scan_method)
            for _ in range(cfg.temporal_layers if cfg.temporal_mamba else 0)
        ]
        self.temporal = nn.Sequential(*layers)
        if cfg.temporal_zero_init:
            for layer in layers:
                nn.init.zeros_(layer.mamba.out_proj.weight)
        self.quantizer = VectorQuantizer(
            cfg.num_codes,
            cfg.code_dim,
            ema=cfg.ema,
            decay=cfg.ema_decay,
            commitment=cfg.commitment,
            dead_threshold=cfg.dead_threshold,
            kmeans_iters=cfg.kmeans_init,
        )
        out_channels = height * (NUM_LABELS if cfg.class_head == "conv" else cfg.class_dim)
        self.decoder = _Decoder(out_channels, cfg)

    def forward(self, frames: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Reconstruct ``frames (b, t, x, y, z)``: ``(logits (b, t, 18, x, y, z), losses)``.

        ``losses``: ``"loss"`` (weighted total), ``"ce"``, ``"lovasz"``, ``"vq"``, and the
        detached logs ``"perplexity"`` and ``"live_codes"``. The logits are a permuted view
        of a channels-last tensor (call ``.contiguous()`` if a layout matters). In training
        mode with ``cfg.train_crop`` set they cover the random training window only.
        """
        frames = self._train_crop(frames)
        latents = self.latents(frames)  # (b, t, h, w, c)
        quantized, _, vq = self.quantizer(latents)
        logits = self._decode_latents(quantized, frames.shape[2:])  # (b, t, x, y, z, k)
        rows, labels = logits.reshape(-1, NUM_LABELS), frames.reshape(-1)
        pick = None
        if self.cfg.lovasz_voxels is not None and labels.numel() > self.cfg.lovasz_voxels:
            pick = torch.randint(labels.numel(), (self.cfg.lovasz_voxels,), device=labels.device)
        ce, sample = cross_entropy(rows, labels, weight=self._class_weights(labels), pick=pick)
        if sample is not None:
            rows, labels = sample, labels[pick]
        lovasz = lovasz_softmax_flat(rows.float().softmax(1), labels)
        cfg = self.cfg
        loss = cfg.ce_weight * ce + cfg.lovasz_weight * lovasz + cfg.vq_weight * vq["vq"]
        losses = {"loss": loss, "ce": ce.detach(), "lovasz": lovasz.detach()}
        losses.update(vq=vq["vq"].detach(), perplexity=vq["perplexity"])
        losses["live_codes"] = vq["live_codes"]
        return logits.permute(0, 1, 5, 2, 3, 4), losses

    def latents(self, frames: Tensor) -> Tensor:
        """Pre-quantization features ``(b, t, h, w, c)``: encoder, then temporal Mamba."""
        self._check_frames(frames)
        batch, steps, x, y, z = frames.shape
        emb = lookup(frames, self.embed.weight)  # (b, t, x, y, z, e)
        maps = emb.reshape(batch * steps, x, y, z * self.cfg.class_dim).permute(0, 3, 1, 2)
        feats = self.encoder(maps)  # (b t, c, h, w)
        _, c, h, w = feats.shape
        seqs = feats.reshape(batch, steps, c, h, w).permute(0, 3, 4, 1, 2)  # (b, h, w, t, c)
        seqs = self.temporal(seqs.reshape(batch * h * w, steps, c))  # (b h w, t, c)
        return seqs.reshape(batch, h, w, steps, c).permute(0, 3, 1, 2, 4)  # (b, t, h, w, c)

    @torch.no_grad()
    def encode(self, frames: Tensor) -> Tensor:
        """Code indices ``(b, t, h, w)`` int64 of ``frames (b, t, x, y, z)``."""
        return self.quantizer.nearest(self.latents(frames).reshape(-1, self.cfg.code_dim)).reshape(
            frames.shape[0], frames.shape[1], *self._latent_shape(frames.shape[2:4])
        )

    def decode(self, codes: Tensor) -> Tensor:
        """Logits ``(b, t, 18, x, y, z)`` of code indices ``codes (b, t, h, w)``."""
        if codes.ndim != 4:
            raise InputError(f"codes must be (b, t, h, w), got shape {tuple(codes.shape)}")
        return self.decode_latents(self.quantizer.lookup(codes))

    def decode_latents(self, latents: Tensor) -> Tensor:
        """Logits ``(b, t, 18, x, y, z)`` of code vectors ``latents (b, t, h, w, c)``: codebook
        entries, or any point between them (an expected embedding, say)."""
        if latents.ndim != 5 or latents.shape[-1] != self.cfg.code_dim:
            raise InputError(
                f"latents must be (b, t, h, w, {self.cfg.code_dim}), got {tuple(latents.shape)}"
            )
        factor = self.cfg.downsample
        grid = (latents.shape[2] * factor, latents.shape[3] * factor, self.height)
        logits = self._decode_latents(latents, grid)
        return logits.permute(0, 1, 5, 2, 3, 4)  # (b, t, k, x, y, z), a view

    def _decode_latents(self, quantized: Tensor, grid: tuple[int, ...]) -> Tensor:
        """Quantized ``(b, t, h, w, c)`` -> channels-last logits ``(b, t, x, y, z, k)``."""
        batch, steps, h, w, c = quantized.shape
        x, y, z = grid
        maps = quantized.reshape(batch * steps, h, w, c).permute(0, 3, 1, 2)  # (b t, c, h, w)
        feats = self.decoder(maps)  # (b t, z e, x, y) or (b t, z k, x, y)
        feats = feats.reshape(batch, steps, z, -1, x, y).permute(0, 1, 4, 5, 2, 3)
        gain = self.cfg.logit_gain
        bias = self.class_bias + gain * self.height_bias  # (z, k)
        if self.cfg.class_head == "conv":  # (b, t, x, y, z, k)
            return torch.add(bias, feats, alpha=gain)
        # the gain scales the small table, and the bias goes into the product in place: each
        # full-size operation would write another (b, t, x, y, z, k) tensor
        table = self.embed.weight.t() * gain if gain != 1.0 else self.embed.weight.t()
        return torch.matmul(feats, table).add_(bias)  # (b, t, x, y, z, e) @ (e, k)

    def _class_weights(self, labels: Tensor) -> Tensor | None:
        """CE weights ``(18,)`` of a batch's labels (``cfg.ce_balance``), or None."""
        if self.cfg.ce_balance <= 0:
            return None
        counts = torch.bincount(labels, minlength=NUM_LABELS).float()
        weights = (counts / counts.sum()).clamp(min=1e-6) ** -self.cfg.ce_balance
        return weights * counts.sum() / (weights * counts).sum()  # voxel mean of 1

    def _train_crop(self, frames: Tensor) -> Tensor:
        crop = self.cfg.train_crop
        if not self.training or crop is None or frames.ndim != 5:
            return frames
        factor = self.cfg.downsample
        crop = max(factor, crop // factor * factor)
        corner = []
        for size in frames.shape[2:4]:
            slots = max(0, size - crop) // factor + 1
            corner.append(int(torch.randint(slots, (1,))) * factor)
        x0, y0 = corner
        return frames[:, :, x0 : x0 + crop, y0 : y0 + crop]

    def _latent_shape(self, xy: tuple[int, ...]) -> tuple[int, int]:
        factor = self.cfg.downsample
        return xy[0] // factor, xy[1] // factor

    def _check_frames(self, frames: Tensor) -> None:
        if frames.ndim != 5 or frames.dtype != torch.int64:
            raise InputError(
                f"frames must be int64 (b, t, x, y, z), got {frames.dtype} {tuple(frames.shape)}"
            )
        factor = self.cfg.downsample
        x, y, z = frames.shape[2:]
        if z != self.height or x % factor or y % factor:
            raise InputError(
                f"frames must have z = {self.height} and x, y divisible by {factor}, "
                f"got {tuple(frames.shape[2:])}"
            )
        if frames.numel() and (int(frames.min()) < 0 or int(frames.max()) >= NUM_LABELS):
            raise InputError(f"frame labels must lie in 0..{NUM_LABELS - 1}")


class ResBlock(nn.Module):
    """GroupNorm-SiLU-conv twice, plus the input (``local``: LayerNorm per position)."""

    def __init__(self, channels: int, kernel: int = 3, local: bool = False) -> None:
        super().__init__()
        norm = PositionNorm if local else _norm  # local: each position normalised alone
        self.body = nn.Sequential(
            norm(channels),
            nn.SiLU(),
            nn.Conv2d(channels, channels, kernel, padding=kernel // 2),
            norm(channels),
            nn.SiLU(),
            nn.Conv2d(channels, channels, kernel, padding=kernel // 2),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x + self.body(x)


class _Encoder(nn.Module):
    def __init__(self, folded: int, cfg: TokenizerConfig) -> None:
        super().__init__()
        self.net = _local_encoder(folded, cfg) if cfg.local_codes else _conv_encoder(folded, cfg)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


def _conv_encoder(folded: int, cfg: TokenizerConfig) -> nn.Sequential:
    ch = cfg.channels
    layers: list[nn.Module] = [nn.Conv2d(folded, ch[0], cfg.in_kernel, padding=cfg.in_kernel // 2)]
    for i in range(len(ch) - 1):
        kernel = cfg.in_kernel if i == 0 else 3
        layers += [ResBlock(ch[i], kernel) for _ in range(cfg.res_blocks)]
        layers.append(nn.Conv2d(ch[i], ch[i + 1], 3, stride=2, padding=1))
    layers += [ResBlock(ch[-1]) for _ in range(cfg.res_blocks)]
    layers += [_norm(ch[-1]), nn.SiLU(), nn.Conv2d(ch[-1], cfg.code_dim, 1)]
    return nn.Sequential(*layers)


def _local_encoder(folded: int, cfg: TokenizerConfig) -> nn.Sequential:
    """:func:`_conv_encoder` with no view across tokens (``cfg.local_codes``)."""
    ch = cfg.channels
    layers: list[nn.Module] = [nn.Conv2d(folded, ch[0], 1)]
    for i in range(len(ch) - 1):
        layers += [ResBlock(ch[i], 1, local=True) for _ in range(cfg.res_blocks)]
        layers.append(nn.Conv2d(ch[i], ch[i + 1], 2, stride=2))
    layers += [ResBlock(ch[-1], 1, local=True) for _ in range(cfg.res_blocks)]
    layers += [PositionNorm(ch[-1]), nn.SiLU(), nn.Conv2d(ch[-1], cfg.code_dim, 1)]
    return nn.Sequential(*layers)


class PositionNorm(nn.Module):
    """LayerNorm over the channels of every position of ``(n, c, h, w)`` on its own."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(channels)

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class _Decoder(nn.Module):
    def __init__(self, folded: int, cfg: TokenizerConfig) -> None:
        super().__init__()
        ch = cfg.channels
        layers: list[nn.Module] = [nn.Conv2d(cfg.code_dim, ch[-1], 3, padding=1)]
        layers += [ResBlock(ch[-1]) for _ in range(cfg.res_blocks)]
        for i in range(len(ch) - 2, -1, -1):
            kernel = cfg.in_kernel if i == 0 else 3
            # 2x2 stride-2 transposed conv: each sub-pixel gets its own weights.
            layers.append(nn.ConvTranspose2d(ch[i + 1], ch[i], 2, stride=2))
            layers += [ResBlock(ch[i], kernel) for _ in range(cfg.res_blocks)]
        layers += [_norm(ch[0]), nn.SiLU()]
        last = nn.Conv2d(ch[0], folded, cfg.in_kernel, padding=cfg.in_kernel // 2)
        with torch.no_grad():  # small start: the logits begin near the class prior
            last.weight.mul_(0.1)
            if last.bias is not None:
                last.bias.zero_()
        self.net = nn.Sequential(*layers, last)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


CLASS_HEADS = ("table", "conv")


def _norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(32, channels // 8), channels)
