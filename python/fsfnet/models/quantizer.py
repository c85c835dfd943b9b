"""Vector quantizer (VQ-VAE, van den Oord et al.) with EMA codebook updates and dead-code
restart.

Dimension letters: ``m`` vectors (all positions flattened), ``k`` codes, ``c`` code width.

The codebook lives in buffers (``codebook``, ``ema_count``, ``ema_sum``, ``initialized``) so
``state_dict`` round-trips the whole quantizer state. With ``ema=False`` the codebook is a
parameter learned by the codebook loss instead.
"""

from __future__ import annotations

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn

from fsfnet.errors import InputError


class VectorQuantizer(nn.Module):
    """Nearest-code quantizer on channels-last vectors ``(..., c)``.

    Args:
        num_codes: codebook size ``k``.
        dim: code width ``c``.
        ema: update the codebook by exponential moving averages (else by gradient).
        decay: EMA decay of the code counts and sums.
        commitment: weight of ``||z - sg(q)||^2`` (beta of VQ-VAE).
        dead_threshold: a code whose EMA count falls below this is restarted on a random
            encoder output of the current batch (0 disables restarts).
        eps: Laplace smoothing of the EMA counts.
        kmeans_iters: Lloyd (k-means) iterations that refine the codebook seeded from the
            first training batch (0: the seed is random batch vectors only).
    """

    codebook: Tensor
    ema_count: Tensor
    ema_sum: Tensor
    initialized: Tensor

    def __init__(
        self,
        num_codes: int = 512,
        dim: int = 128,
        ema: bool = True,
        decay: float = 0.99,
        commitment: float = 0.25,
        dead_threshold: float = 1.0,
        eps: float = 1e-5,
        kmeans_iters: int = 0,
    ) -> None:
        super().__init__()
        if num_codes < 1 or dim < 1:
            raise InputError(f"num_codes and dim must be positive, got {num_codes}, {dim}")
        if not 0.0 <= decay < 1.0:
            raise InputError(f"decay must be in [0, 1), got {decay}")
        self.num_codes, self.dim, self.ema = num_codes, dim, ema
        self.decay, self.commitment, self.eps = decay, commitment, eps
        self.dead_threshold = dead_threshold
        self.kmeans_iters = kmeans_iters
        codebook = torch.randn(num_codes, dim) / dim**0.5
        if ema:
            self.register_buffer("codebook", codebook)
        else:
            self.codebook = nn.Parameter(codebook)
        self.register_buffer("ema_count", torch.ones(num_codes))
        self.register_buffer("ema_sum", codebook.clone())
        # False until the first training batch seeds the codebook with encoder outputs.
        self.register_buffer("initialized", torch.tensor(False))

    def forward(self, z: Tensor) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """Quantize ``z (..., c)``.

        Returns:
            ``(quantized, indices, losses)``: ``quantized`` like ``z`` with straight-through
            gradients (``z + sg(q - z)``), ``indices (...)`` int64, and ``losses`` with
            ``"vq"`` (commitment, plus the codebook term without EMA), ``"perplexity"`` and
            ``"live_codes"`` (codes used in this batch; both detached, for logs).
        """
        if z.shape[-1] != self.dim:
            raise InputError(f"z must end in the code width {self.dim}, got {tuple(z.shape)}")
        flat = z.reshape(-1, self.dim).float()  # (m, c)
        if self.training and not bool(self.initialized):
            self._seed(flat.detach())
        indices = self.nearest(flat.detach())
        quantized = self.codebook[indices]  # (m, c)
        if self.training and self.ema:
            self._ema_update(flat.detach(), indices)
        losses = {"vq": self.commitment * F.mse_loss(flat, quantized.detach())}
        if not self.ema:
            losses["vq"] = losses["vq"] + F.mse_loss(quantized, flat.detach())
        counts = torch.bincount(indices, minlength=self.num_codes).float()
        probs = counts / counts.sum()
        entropy = -(probs * torch.log(probs.clamp(min=1e-12))).sum()
        losses["perplexity"] = entropy.exp().detach()
        losses["live_codes"] = (counts > 0).sum().float()
        straight = flat + (quantized - flat).detach()
        return straight.reshape(z.shape).to(z.dtype), indices.reshape(z.shape[:-1]), losses

    @torch.no_grad()
    def nearest(self, flat: Tensor) -> Tensor:
        """Index of the nearest code (squared L2) for each row of ``flat (m, c)``, in float32
        whatever autocast says: in half precision the large norms cancel and pick wrong codes."""
        flat = flat.float()
        codebook = self.codebook.detach().float()
        with torch.autocast(flat.device.type, enabled=False):
            dist2 = (
                flat.square().sum(1, keepdim=True)
                - 2 * flat @ codebook.t()
                + codebook.square().sum(1)[None]
            )  # (m, k)
        return dist2.argmin(1)

    def lookup(self, indices: Tensor) -> Tensor:
        """Codes of ``indices (...)`` -> ``(..., c)``."""
        if indices.dtype != torch.int64:
            raise InputError(f"indices must be int64, got {indices.dtype}")
        if indices.numel() and (int(indices.min()) < 0 or int(indices.max()) >= self.num_codes):
            raise InputError(f"indices must lie in [0, {self.num_codes}), got out-of-range ones")
        return self.codebook[indices]

    @torch.no_grad()
    def _seed(self, flat: Tensor) -> None:
        picks = _random_rows(flat, self.num_codes)
        for _ in range(self.kmeans_iters):
            picks = _lloyd_step(flat, picks)
        _broadcast(picks)
        self.codebook.data.copy_(picks)
        self.ema_sum.copy_(picks)
        self.ema_count.fill_(1.0)
        self.initialized.fill_(True)

    @torch.no_grad()
    def _ema_update(self, flat: Tensor, indices: Tensor) -> None:
        onehot_sum = torch.zeros_like(self.ema_sum).index_add_(0, indices, flat)  # (k, c)
        counts = torch.bincount(indices, minlength=self.num_codes).float()
        _all_reduce(counts)
        _all_reduce(onehot_sum)
        self.ema_count.mul_(self.decay).add_(counts, alpha=1 - self.decay)
        self.ema_sum.mul_(self.decay).add_(onehot_sum, alpha=1 - self.decay)
        total = self.ema_count.sum()
        smoothed = (self.ema_count + self.eps) / (total + self.num_codes * self.eps) * total
        self.codebook.data.copy_(self.ema_sum / smoothed[:, None])
        if self.dead_threshold > 0:
            self._restart_dead(flat)

    @torch.no_grad()
    def _restart_dead(self, flat: Tensor) -> None:
        dead = self.ema_count < self.dead_threshold
        n_dead = int(dead.sum())
        if n_dead == 0:
            return
        picks = _random_rows(flat, n_dead)
        _broadcast(picks)
        self.codebook.data[dead] = picks
        self.ema_sum[dead] = picks * self.dead_threshold
        self.ema_count[dead] = self.dead_threshold


def _random_rows(flat: Tensor, count: int) -> Tensor:
    """``count`` rows of ``flat`` drawn uniformly at random (with replacement)."""
    return flat[torch.randint(flat.shape[0], (count,), device=flat.device)]


def _lloyd_step(flat: Tensor, centers: Tensor) -> Tensor:
    """One k-means step: each center moves to the mean of its rows (unused ones stay)."""
    with torch.autocast(flat.device.type, enabled=False):  # float32, as in nearest()
        dist2 = centers.square().sum(1)[None] - 2 * flat @ centers.t()  # (m, k), up to a row term
    assign = dist2.argmin(1)
    sums = torch.zeros_like(centers).index_add_(0, assign, flat)
    counts = torch.bincount(assign, minlength=centers.shape[0]).float()[:, None]
    return torch.where(counts > 0, sums / counts.clamp(min=1.0), centers)


def _all_reduce(tensor: Tensor) -> None:
    if dist.is_available() and dist.is_initialized():
        dist.all_reduce(tensor)


def _broadcast(tensor: Tensor) -> None:
    if dist.is_available() and dist.is_initialized():
        dist.broadcast(tensor, src=0)
