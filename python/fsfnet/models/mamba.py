"""Mamba block (Gu and Dao, 2023) in plain PyTorch, a pre-norm residual wrapper, and 2D scan
orders so that a Mamba can mix a token map.

Dimension letters: ``b`` batch, ``l`` sequence, ``c`` model width, ``e`` inner width
(``expand * c``), ``n`` state size, ``r`` dt rank, ``h w`` token map.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fsfnet.errors import InputError
from fsfnet.models.scan import selective_scan

__all__ = ["SCAN_ORDERS", "Mamba", "Mamba2D", "ResidualMamba", "selective_scan"]

SCAN_ORDERS = ("row", "row_reverse", "col", "col_reverse")


class Mamba(nn.Module):
    """The selective-SSM block: ``(b, l, c) -> (b, l, c)``, causal along ``l``."""

    def __init__(
        self,
        d_model: int,
        d_state: int = 16,
        d_conv: int = 4,
        expand: int = 2,
        dt_rank: int | None = None,
        dt_min: float = 0.001,
        dt_max: float = 0.1,
        dt_init_floor: float = 1e-4,
        scan_method: str = "auto",
    ) -> None:
        super().__init__()
        self.d_inner = expand * d_model
        self.d_state = d_state
        self.dt_rank = dt_rank or math.ceil(d_model / 16)
        self.scan_method = scan_method
        self.in_proj = nn.Linear(d_model, 2 * self.d_inner, bias=False)
        # Depthwise conv padded on both sides by d_conv - 1; keeping the first l outputs makes
        # it causal.
        self.conv1d = nn.Conv1d(
            self.d_inner, self.d_inner, d_conv, groups=self.d_inner, padding=d_conv - 1
        )
        self.x_proj = nn.Linear(self.d_inner, self.dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(self.dt_rank, self.d_inner, bias=True)
        self.out_proj = nn.Linear(self.d_inner, d_model, bias=False)

        # dt_proj weights scaled so that dt starts near its bias: uniform in +-dt_rank^-0.5.
        bound = self.dt_rank**-0.5
        nn.init.uniform_(self.dt_proj.weight, -bound, bound)
        # dt bias: softplus(bias) log-uniform in [dt_min, dt_max] (clamped below by the
        # floor); the bias is the inverse softplus, log(expm1(dt)) = dt + log(-expm1(-dt)).
        dt = torch.exp(
            torch.rand(self.d_inner) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min)
        ).clamp(min=dt_init_floor)
        with torch.no_grad():
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))
        self.dt_proj.bias._no_weight_decay = True  # type: ignore[attr-defined]
        # S4D-real initialisation: A[d, n] = -(n + 1), so each channel has decay rates 1..N;
        # stored as log in float32 (A = -exp(A_log) stays negative, the scan stable).
        a_init = torch.arange(1, d_state + 1, dtype=torch.float32).repeat(self.d_inner, 1)
        self.A_log = nn.Parameter(torch.log(a_init))
        self.A_log._no_weight_decay = True  # type: ignore[attr-defined]
        self.D = nn.Parameter(torch.ones(self.d_inner))  # skip connection, starts at identity
        self.D._no_weight_decay = True  # type: ignore[attr-defined]

    def forward(self, x: Tensor) -> Tensor:
        """``x (b, l, c)`` -> ``(b, l, c)``."""
        xz = self.in_proj(x).transpose(1, 2)  # (b, 2e, l)
        u, z = xz.chunk(2, dim=1)  # (b, e, l) each
        u = F.silu(causal_depthwise_conv1d(u, self.conv1d.weight, self.conv1d.bias))
        x_dbl = self.x_proj(u.transpose(1, 2))  # (b, l, r + 2n)
        dt, B, C = torch.split(x_dbl, [self.dt_rank, self.d_state, self.d_state], dim=-1)
        delta = (dt @ self.dt_proj.weight.t()).transpose(1, 2)  # (b, e, l), bias in the scan
        A = -torch.exp(self.A_log.float())  # (e, n)
        y = selective_scan(
            u,
            delta,
            A,
            B.transpose(1, 2),  # (b, n, l), a view
            C.transpose(1, 2),
            self.D.float(),
            z,
            delta_bias=self.dt_proj.bias.float(),
            delta_softplus=True,
            method=self.scan_method,
        )
        return self.out_proj(y.transpose(1, 2))  # (b, l, c)


def causal_depthwise_conv1d(u: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """Causal depthwise conv of ``u (b, e, l)`` with ``weight (e, 1, k)``: output ``t`` sees
    inputs ``t - k + 1 .. t``. On the CPU written as ``k`` shifted multiply-adds, several
    times faster than ``conv1d``'s depthwise backward there."""
    kernel = weight.shape[-1]
    if u.device.type != "cpu":
        return F.conv1d(u, weight, bias, padding=kernel - 1, groups=u.shape[1])[..., : u.shape[2]]
    length = u.shape[2]
    # Channels last, as the block holds its activations: the result is a (b, e, l) view of
    # (b, l, e) memory, which the scan and x_proj read without a copy.
    padded = F.pad(u.transpose(1, 2), (0, 0, kernel - 1, 0))  # (b, k - 1 + l, e)
    out = padded[:, :length] * weight[:, 0, 0]
    for k in range(1, kernel):
        out = torch.addcmul(out, padded[:, k : k + length], weight[:, 0, k])
    out = out if bias is None else out + bias
    return out.transpose(1, 2)


class ResidualMamba(nn.Module):
    """Pre-norm residual Mamba: ``x + Mamba(LayerNorm(x))`` on ``(b, l, c)``."""

    def __init__(self, d_model: int, **mamba_kwargs: Any) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d_model)
        self.mamba = Mamba(d_model, **mamba_kwargs)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.mamba(self.norm(x))


def flatten_2d(x: Tensor, order: str) -> Tensor:
    """Token map ``(b, c, h, w)`` -> sequence ``(b, h * w, c)`` in scan ``order``."""
    if order not in SCAN_ORDERS:
        raise InputError(f"order must be one of {SCAN_ORDERS}, got {order!r}")
    if order.startswith("col"):
        x = x.transpose(2, 3)  # (b, c, w, h): columns become rows
    seq = x.flatten(2).transpose(1, 2)  # (b, l, c)
    return seq.flip(1) if order.endswith("reverse") else seq


def unflatten_2d(seq: Tensor, order: str, height: int, width: int) -> Tensor:
    """Inverse of :func:`flatten_2d`: ``(b, h * w, c)`` -> ``(b, c, h, w)``."""
    if order not in SCAN_ORDERS:
        raise InputError(f"order must be one of {SCAN_ORDERS}, got {order!r}")
    if order.endswith("reverse"):
        seq = seq.flip(1)
    if order.startswith("col"):
        return seq.transpose(1, 2).reshape(seq.shape[0], -1, width, height).transpose(2, 3)
    return seq.transpose(1, 2).reshape(seq.shape[0], -1, height, width)


class Mamba2D(nn.Module):
    """Mixes a token map ``(b, c, h, w)`` with one Mamba scanned in several orders.

    The orders share the weights and run as one batch of ``len(orders) * b`` sequences; the
    outputs, mapped back onto the map, are averaged and added to the input (pre-norm).
    """

    def __init__(
        self, d_model: int, orders: tuple[str, ...] = SCAN_ORDERS, **mamba_kwargs: Any
    ) -> None:
        super().__init__()
        for order in orders:
            if order not in SCAN_ORDERS:
                raise InputError(f"orders must be taken from {SCAN_ORDERS}, got {order!r}")
        if not orders:
            raise InputError("orders must name at least one scan order")
        self.orders = tuple(orders)
        self.norm = nn.LayerNorm(d_model)
        self.mamba = Mamba(d_model, **mamba_kwargs)

    def forward(self, x: Tensor) -> Tensor:
        batch, _, height, width = x.shape
        normed = self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)  # (b, c, h, w)
        seqs = torch.cat([flatten_2d(normed, order) for order in self.orders])  # (o b, l, c)
        out = self.mamba(seqs).split(batch)
        mixed = sum(
            unflatten_2d(seq, order, height, width)
            for seq, order in zip(out, self.orders, strict=True)
        )
        return x + mixed / len(self.orders)
