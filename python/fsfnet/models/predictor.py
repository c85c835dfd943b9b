"""U-Mamba future-token predictor (stage 2, paper Sec. 3.3) and the VQ-Mamba wrapper.

Dimension letters: ``b`` batch, ``t`` history frames (``H``), ``f`` future frames (``F``),
``k`` codes, ``e`` code-embedding width, ``c`` channels, ``h w`` token map.

From the history frames' code maps to logits over the codebook for every future frame:
code embeddings (initialised from the tokenizer's codebook), a causal temporal Mamba across
the history frames at every position, the frames folded into channels, then a U-Net with
``len(channels)`` scales (2x downsampling between scales) whose every scale mixes its token
map with :class:`~fsfnet.models.mamba.Mamba2D` blocks (several scan orders), skip
connections, and a 1x1 head to ``F * K`` logits. A learned bonus per future frame
(``copy_prior`` at the start) is added to the logit of the last history frame's code at each
position, so the predictor can start from "nothing moves" and learn the changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fsfnet.errors import InputError
from fsfnet.losses import cross_entropy
from fsfnet.models.ego_align import ALIGNED_BANDS
from fsfnet.models.mamba import SCAN_ORDERS, Mamba2D, ResidualMamba
from fsfnet.models.row_ops import argmax_along, softmax_last
from fsfnet.models.tokenizer import Tokenizer, TokenizerConfig

DECODES = ("argmax", "expected")


@dataclass
class PredictorConfig:
    # Widths of the U-Net scales (3 scales: 50, 25, 13 on the paper's 50 x 50 token map).
    channels: tuple[int, ...] = (128, 256, 512)
    blocks: int = 1  # Mamba2D blocks per scale on each side of the U
    orders: tuple[str, ...] = SCAN_ORDERS  # 2D scan orders of every Mamba2D block
    d_state: int = 16
    temporal_mamba: bool = True  # temporal Mamba across the history frames per position
    freeze_embeddings: bool = False  # keep the code embeddings at the tokenizer's codebook
    # Start of a learned logit bonus (one per future frame) for the last history frame's code
    # at each position: > 0 starts the predictor near "copy the last codes" (log K: p = 0.5),
    # so training learns the changes. 0 starts it uniform (the bonus still learns).
    copy_prior: float = 0.0
    # Beyond the paper (models/ego_align.py): each future frame is predicted from the history
    # warped into that frame by the BEV-flow ego motion (its codes and the share of each
    # token the warp covers), one future frame per pass; the copy bonus then starts from the
    # warped last frame, i.e. the tokenized BEV-flow forecast. False: the paper's form, every
    # future frame at once from the history codes as they were recorded.
    ego_align: bool = False
    # With ego_align, what the aligned history holds in the band entering the grid, which no
    # history frame saw: "copy" (each frame's own columns there) or "extend" (the static
    # voxels of the nearest edge column, as the BEV flow's edge="extend").
    aligned_band: str = "copy"
    # Beyond the paper: weight of a voxel-level loss added to the code cross-entropy, the
    # cross-entropy of the future labels against the frozen decoder's output for the
    # expected code embedding (the softmax over codes times the codebook). A code that
    # decodes to the right voxels then counts as right, whichever index the codebook gave
    # it. Decoded on a random window of ``voxel_crop`` x ``voxel_crop`` tokens. 0: off.
    voxel_loss: float = 0.0
    voxel_crop: int = 8
    # How the forecast codes become the VQ-Mamba forecast: "argmax" (the paper: the most
    # likely code of every token, decoded) or "expected" (beyond the paper: the expected code
    # embedding under the predicted distribution, decoded; what the voxel loss trains).
    decode: str = "argmax"
    scan_method: str = "auto"

    def __post_init__(self) -> None:
        if len(self.channels) < 1:
            raise InputError("predictor channels must name at least one scale")
        if self.aligned_band not in ALIGNED_BANDS:
            raise InputError(
                f"predictor.aligned_band must be one of {ALIGNED_BANDS}, got {self.aligned_band!r}"
            )
        if self.decode not in DECODES:
            raise InputError(f"predictor.decode must be one of {DECODES}, got {self.decode!r}")

    @classmethod
    def paper(cls) -> PredictorConfig:
        return cls()

    @classmethod
    def tiny(cls) -> PredictorConfig:
        """Trains on a CPU in minutes."""
        return cls(
            channels=(32, 64, 64),
            orders=("row", "col_reverse"),
            d_state=8,
            copy_prior=6.0,
            ego_align=True,
            # the band as the BEV-flow input has it (fusion.bev_edge): VQ-Mamba +1.0 / +1.6 /
            # +2.3 / +1.8 mIoU on the demo's test scenes against "copy"
            aligned_band="extend",
            voxel_loss=1.0,
        )


class Predictor(nn.Module):
    """History codes ``(b, H, h, w)`` -> logits ``(b, F, K, h, w)`` over the future codes.

    ``num_codes`` and ``code_dim`` are the tokenizer's codebook size and width (the code
    embeddings start from its codebook), ``history`` and ``future`` the frames H and F.
    """

    def __init__(
        self, cfg: PredictorConfig, *, num_codes: int, code_dim: int, history: int, future: int
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.num_codes, self.code_dim = num_codes, code_dim
        self.history, self.future = history, future
        mamba_kwargs = {"d_state": cfg.d_state, "scan_method": cfg.scan_method}
        self.embed = nn.Embedding(self.num_codes, self.code_dim)
        self.embed.weight.requires_grad_(not cfg.freeze_embeddings)
        self.temporal = (
            ResidualMamba(self.code_dim, **mamba_kwargs) if cfg.temporal_mamba else nn.Identity()
        )
        ch = cfg.channels
        aligned = cfg.ego_align
        stem_in = self.history * (self.code_dim + 1) if aligned else self.history * self.code_dim
        self.stem = nn.Conv2d(stem_in, ch[0], 1)
        # aligned: one future frame per pass, told which one by an embedding
        self.horizon_embed = nn.Embedding(self.future, ch[0]) if aligned else None
        self.down_blocks = nn.ModuleList(
            nn.Sequential(*[Mamba2D(c, cfg.orders, **mamba_kwargs) for _ in range(cfg.blocks)])
            for c in ch
        )
        self.downs = nn.ModuleList(
            nn.Conv2d(ch[i], ch[i + 1], 3, stride=2, padding=1) for i in range(len(ch) - 1)
        )
        self.merges = nn.ModuleList(
            nn.Conv2d(ch[i + 1] + ch[i], ch[i], 1) for i in range(len(ch) - 1)
        )
        self.up_blocks = nn.ModuleList(
            nn.Sequential(*[Mamba2D(c, cfg.orders, **mamba_kwargs) for _ in range(cfg.blocks)])
            for c in ch[:-1]
        )
        self.head_norm = nn.GroupNorm(1, ch[0])
        self.head = nn.Conv2d(ch[0], (1 if aligned else self.future) * self.num_codes, 1)
        self.copy_logit = nn.Parameter(torch.full((self.future,), float(cfg.copy_prior)))

    def init_embeddings(self, codebook: Tensor) -> None:
        """Copy the tokenizer's codebook ``(K, code_dim)`` into the code embeddings."""
        if tuple(codebook.shape) != tuple(self.embed.weight.shape):
            raise InputError(
                f"codebook must be {tuple(self.embed.weight.shape)}, got {tuple(codebook.shape)}"
            )
        with torch.no_grad():
            self.embed.weight.copy_(codebook)

    def forward(
        self,
        history_codes: Tensor,
        future_codes: Tensor | None = None,
        covered: Tensor | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Logits ``(b, F, K, h, w)``; with ``future_codes (b, F, h, w)`` the losses
        ``"loss"`` (= ``"ce"``, cross-entropy), ``"accuracy"`` (code accuracy) and
        ``"repeat_accuracy"`` (the accuracy of repeating the last history frame's codes).

        Paper form: ``history_codes (b, H, h, w)``. With ``cfg.ego_align``: the codes of the
        history seen from each future frame, ``(b, F, H, h, w)``, and ``covered`` (same
        shape, float in [0, 1]), the share of each token's cells that the warp filled.
        """
        cfg = self.cfg
        if cfg.ego_align:
            self._check_aligned(history_codes, covered)
            batch, _, steps, h, w = history_codes.shape
            codes = history_codes.flatten(0, 1)  # (b f, t, h, w)
            last = history_codes[:, :, -1]  # (b, f, h, w)
        else:
            self._check_codes(history_codes, self.history, "history_codes")
            batch, steps, h, w = history_codes.shape
            codes = history_codes
            last = history_codes[:, -1:].expand(batch, self.future, h, w)
        n = codes.shape[0]
        emb = self.embed(codes)  # (n, t, h, w, e)
        seqs = emb.permute(0, 2, 3, 1, 4).reshape(n * h * w, steps, -1)  # (n h w, t, e)
        maps = self.temporal(seqs).reshape(n, h, w, steps * self.code_dim).permute(0, 3, 1, 2)
        if covered is not None and cfg.ego_align:
            maps = torch.cat([maps, covered.flatten(0, 1).to(maps.dtype)], 1)
        x = self.stem(maps)  # (n, c0, h, w)
        if self.horizon_embed is not None:
            horizon = torch.arange(self.future, device=x.device).repeat(batch)  # (n,)
            x = x + self.horizon_embed(horizon)[:, :, None, None]
        skips = []
        for i, block in enumerate(self.down_blocks):
            x = block(x)
            if i < len(self.downs):
                skips.append(x)
                x = self.downs[i](x)
        for i in range(len(skips) - 1, -1, -1):
            skip = skips[i]
            x = F.interpolate(x, size=skip.shape[2:], mode="nearest")
            x = self.up_blocks[i](self.merges[i](torch.cat([x, skip], 1)))
        logits = self.head(F.silu(self.head_norm(x)))
        # float32 from here (autocast leaves the head in half precision): the copy bonus and
        # the loss are full precision
        logits = logits.float().reshape(batch, self.future, self.num_codes, h, w)
        bonus = self.copy_logit.view(1, -1, 1, 1, 1).expand(batch, -1, 1, h, w)
        logits = logits.scatter_add(2, last[:, :, None], bonus)  # + copy_logit[f] at the last code
        if future_codes is None:
            return logits, {}
        self._check_codes(future_codes, self.future, "future_codes")
        ce = F.cross_entropy(logits.transpose(1, 2), future_codes)  # classes on dim 1
        accuracy = (logits.argmax(2) == future_codes).float().mean()
        repeat = (last == future_codes).float().mean()
        losses = {"loss": ce, "ce": ce.detach(), "accuracy": accuracy, "repeat_accuracy": repeat}
        return logits, losses

    @torch.no_grad()
    def predict(self, history_codes: Tensor, covered: Tensor | None = None) -> Tensor:
        """Most likely future codes ``(b, F, h, w)`` int64 (arguments as :meth:`forward`)."""
        return self(history_codes, covered=covered)[0].argmax(2)

    def _check_aligned(self, codes: Tensor, covered: Tensor | None) -> None:
        if codes.ndim != 5 or codes.shape[1:3] != (self.future, self.history):
            raise InputError(
                f"with ego_align, history_codes must be (b, {self.future}, {self.history}, h, w),"
                f" got {tuple(codes.shape)}"
            )
        self._check_codes(codes.flatten(0, 1), self.history, "history_codes")
        if covered is None or covered.shape != codes.shape:
            raise InputError(
                "with ego_align, covered must be given with the shape of history_codes, got "
                f"{None if covered is None else tuple(covered.shape)}"
            )

    def _check_codes(self, codes: Tensor, frames: int, name: str) -> None:
        if codes.ndim != 4 or codes.dtype != torch.int64 or codes.shape[1] != frames:
            raise InputError(
                f"{name} must be int64 (b, {frames}, h, w), got {codes.dtype} {tuple(codes.shape)}"
            )
        if codes.numel() and (int(codes.min()) < 0 or int(codes.max()) >= self.num_codes):
            raise InputError(f"{name} must lie in [0, {self.num_codes})")


class VQMamba(nn.Module):
    """Tokenizer + predictor: the learned coarse forecaster ``P_VQ`` of the paper.

    Targets: the tokenizer encodes ``history + future`` as one sequence; its temporal Mamba
    is causal, so the first ``H`` codes equal those of the history alone (what the predictor
    sees at test time) and the last ``F`` are the codes of the true future in context.
    """

    def __init__(
        self,
        tokenizer_cfg: TokenizerConfig,
        predictor_cfg: PredictorConfig,
        *,
        height: int,
        history: int,
        future: int,
    ) -> None:
        super().__init__()
        self.tokenizer = Tokenizer(tokenizer_cfg, height)
        self.predictor = Predictor(
            predictor_cfg,
            num_codes=tokenizer_cfg.num_codes,
            code_dim=tokenizer_cfg.code_dim,
            history=history,
            future=future,
        )
        self.sync_embeddings()

    def sync_embeddings(self) -> None:
        """Start the predictor's code embeddings from the (trained) tokenizer codebook: call
        once when the predictor stage begins."""
        self.predictor.init_embeddings(self.tokenizer.quantizer.codebook.detach())

    @torch.no_grad()
    def history_inputs(
        self, history: Tensor, past_motion: np.ndarray | None = None
    ) -> dict[str, Tensor]:
        """The predictor's inputs for history frames ``(b, H, x, y, z)`` int64: the history
        codes ``(b, H, h, w)``, or with ``ego_align`` the codes of the history seen from each
        future frame ``(b, F, H, h, w)`` and the share of each token the warp covered."""
        if not self.predictor.cfg.ego_align:
            return {"history_codes": self.tokenizer.encode(history)}
        return self._aligned_inputs(history, past_motion)[0]

    def _aligned_inputs(
        self, history: Tensor, past_motion: np.ndarray | None
    ) -> tuple[dict[str, Tensor], Tensor, Tensor]:
        """The ego-aligned predictor inputs, the aligned frames ``(b, F, H, x, y, z)`` and
        the covered columns ``(b, F, H, x, y)`` (bool) they came from."""
        frames, covered, cells = self._aligned(history, past_motion)
        codes = self.tokenizer.encode(frames.flatten(0, 1)).unflatten(0, frames.shape[:2])
        return {"history_codes": codes, "covered": covered}, frames, cells

    @torch.no_grad()
    def forecast_with_quality(
        self, history: Tensor, past_motion: np.ndarray | None = None
    ) -> tuple[Tensor, Tensor]:
        """:meth:`forecast_latents` and, per future frame, two maps ``(b, F, 2, x, y)``
        float32 in [0, 1] that say how far each coarse forecast can be trusted at a column,
        computed from the history alone:

        0. covered: 1 where the BEV-flow warp of the last history frame into that future
           frame came from inside the grid, 0 in the band entering the grid (where the warp
           knows nothing and leaves free space);
        1. reconstruction: the share of the column's voxels the tokenizer gets right when it
           codes and decodes that warped last frame (a world it cannot code, it cannot
           forecast either).
        """
        if self.predictor.cfg.ego_align:
            inputs, frames, cells = self._aligned_inputs(history, past_motion)
            codes = inputs["history_codes"]
        else:
            inputs = {"history_codes": self.tokenizer.encode(history)}
            frames, _, cells = self._aligned(history, past_motion)
            codes = self.tokenizer.encode(frames.flatten(0, 1)).unflatten(0, frames.shape[:2])
        logits, _ = self.predictor(**inputs)
        last = frames[:, :, -1]  # (b, F, x, y, z)
        decoded = argmax_along(self.tokenizer.decode(codes[:, :, -1]), 2)  # (b, F, x, y, z)
        recon = (decoded == last).float().mean(-1)
        quality = torch.stack([cells[:, :, -1].float(), recon], dim=2)
        return self.latents_of(logits), quality

    @torch.no_grad()
    def target_codes(
        self, history: Tensor, future: Tensor, past_motion: np.ndarray | None = None
    ) -> tuple[dict[str, Tensor], Tensor]:
        """``(predictor inputs, future_codes (b, F, h, w))`` from frames (``past_motion``: see
        :meth:`aligned`).

        The tokenizer's temporal Mamba is causal, so encoding a history followed by a future
        frame gives the history the codes it gets alone (what the predictor sees at test
        time) and the future frame its codes in that context, the predictor's target.
        """
        steps = history.shape[1]
        if not self.predictor.cfg.ego_align:
            codes = self.tokenizer.encode(torch.cat([history, future], 1))
            return {"history_codes": codes[:, :steps]}, codes[:, steps:]
        frames, covered = self.aligned(history, past_motion)  # (b, f, t, x, y, z)
        sequences = torch.cat([frames, future[:, :, None]], 2)  # (b, f, t + 1, x, y, z)
        codes = self.tokenizer.encode(sequences.flatten(0, 1)).unflatten(0, frames.shape[:2])
        inputs = {"history_codes": codes[:, :, :steps], "covered": covered}
        return inputs, codes[:, :, steps]

    @torch.no_grad()
    def aligned(
        self, history: Tensor, past_motion: np.ndarray | None = None
    ) -> tuple[Tensor, Tensor]:
        """The history seen from each future frame (:mod:`fsfnet.models.ego_align`):
        frames int64 ``(b, F, H, x, y, z)`` and the covered share of every token, float32
        ``(b, F, H, h, w)``, on the device of ``history``. ``past_motion``, the windows'
        past relative ego motions ``(b, H - 1, 4, 4)`` (``rel_motion[:, :H - 1]``), gives the
        ego motion (extrapolated by :func:`fsfnet.ego_motion.future_motion`); None estimates
        it from the frames. Every method that reads the history takes it the same way."""
        frames, share, _ = self._aligned(history, past_motion)
        return frames, share

    @torch.no_grad()
    def coverage(self, history: Tensor, past_motion: np.ndarray | None = None) -> Tensor:
        """Trust map 0 of :meth:`forecast_with_quality` alone, float32 ``(b, F, x, y)``."""
        return self._aligned(history, past_motion)[2][:, :, -1].float()

    def _aligned(
        self, history: Tensor, past_motion: np.ndarray | None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`aligned` plus the covered columns themselves, bool ``(b, F, H, x, y)``."""
        from fsfnet.ego_motion import window_homographies
        from fsfnet.models.ego_align import align_history

        steps = self.predictor.future
        labels = history.detach().to("cpu", torch.uint8).numpy()
        motion = None
        if past_motion is not None:
            motion = window_homographies(past_motion, steps, labels.shape[2:4])
        frames, covered = align_history(labels, steps, motion, self.predictor.cfg.aligned_band)
        factor = self.tokenizer.cfg.downsample
        cells = torch.from_numpy(covered).to(history.device)
        share = F.avg_pool2d(cells.float().flatten(0, 2), factor).unflatten(0, covered.shape[:3])
        return torch.from_numpy(frames).to(history.device, torch.long), share, cells

    @torch.no_grad()
    def forecast_latents(self, history: Tensor, past_motion: np.ndarray | None = None) -> Tensor:
        """The code vectors ``(b, F, h, w, c)`` the forecast decodes: the most likely codes'
        entries, or with ``predictor.decode="expected"`` the expected embeddings."""
        logits, _ = self.predictor(**self.history_inputs(history, past_motion))
        return self.latents_of(logits)

    def latents_of(self, logits: Tensor) -> Tensor:
        """Predictor logits ``(b, F, K, h, w)`` -> code vectors ``(b, F, h, w, c)``."""
        if self.predictor.cfg.decode == "expected":
            return expected_embedding(self.tokenizer, logits)
        return self.tokenizer.quantizer.lookup(logits.argmax(2))

    @torch.no_grad()
    def forecast_probs(self, history: Tensor, past_motion: np.ndarray | None = None) -> Tensor:
        """Coarse forecast ``S^_p``: class probabilities ``(b, F, 18, x, y, z)`` (float32)."""
        return self.probs_of(self.forecast_latents(history, past_motion))

    def probs_of(self, latents: Tensor) -> Tensor:
        """Code vectors ``(b, F, h, w, c)`` -> decoded class probabilities (float32)
        ``(b, F, 18, x, y, z)``, a view of channels-last memory (the fusion reads them so)."""
        logits = self.tokenizer.decode_latents(latents).float().movedim(2, -1)
        return softmax_last(logits).movedim(-1, 2)  # softmax over contiguous rows


def expected_embedding(tokenizer: Tokenizer, logits: Tensor) -> Tensor:
    """The code vector ``(b, F, h, w, c)`` expected under the softmax of predictor logits
    ``(b, F, K, h, w)`` over the (fixed) codebook of ``tokenizer``."""
    codebook = tokenizer.quantizer.codebook.detach().float()  # (K, c)
    return torch.einsum("bfkhw,kc->bfhwc", logits.float().softmax(2), codebook)


def decoded_loss(tokenizer: Tokenizer, logits: Tensor, future: Tensor, crop: int) -> Tensor:
    """Cross-entropy of ``future`` labels ``(b, F, x, y, z)`` against the decoding of the
    expected code embedding of ``logits (b, F, K, h, w)``, on one random window of
    ``crop`` x ``crop`` tokens (the decoder's convs are local). Gradients reach the logits
    through the decoder, which is not trained here."""
    h, w = logits.shape[-2:]
    factor = tokenizer.cfg.downsample
    crop_h, crop_w = min(crop, h), min(crop, w)
    top = int(torch.randint(h - crop_h + 1, (1,)))
    left = int(torch.randint(w - crop_w + 1, (1,)))
    expected = expected_embedding(tokenizer, logits[..., top : top + crop_h, left : left + crop_w])
    grid = (crop_h * factor, crop_w * factor, tokenizer.height)
    decoded = tokenizer._decode_latents(expected, grid)  # (b, F, x, y, z, 18)
    rows = slice(top * factor, (top + crop_h) * factor)
    cols = slice(left * factor, (left + crop_w) * factor)
    labels = future[:, :, rows, cols].reshape(-1)
    return cross_entropy(decoded.reshape(-1, decoded.shape[-1]).float(), labels)[0]
