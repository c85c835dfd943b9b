"""Mamba block: causality, initialisation, scan-form agreement, 2D scan orders."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from fsfnet.errors import InputError
from fsfnet.models.mamba import (
    SCAN_ORDERS,
    Mamba,
    Mamba2D,
    ResidualMamba,
    causal_depthwise_conv1d,
    flatten_2d,
    unflatten_2d,
)


def test_mamba_is_causal_and_keeps_shape() -> None:
    torch.manual_seed(0)
    block = Mamba(8, d_state=4)
    x = torch.randn(2, 20, 8)
    y = block(x)
    assert y.shape == x.shape
    x2 = x.clone()
    x2[:, 10] += 1.0
    y2 = block(x2)
    torch.testing.assert_close(y2[:, :10], y[:, :10])
    assert (y2[:, 10:] - y[:, 10:]).abs().max() > 1e-3


def test_initialisation() -> None:
    block = Mamba(32, d_state=16, dt_min=0.001, dt_max=0.1)
    assert block.A_log.dtype == torch.float32 and block.dt_proj.bias.dtype == torch.float32
    A = -torch.exp(block.A_log)
    torch.testing.assert_close(A[5], -torch.arange(1.0, 17.0))
    dt = F.softplus(block.dt_proj.bias)
    assert dt.min() >= 0.001 - 1e-6 and dt.max() <= 0.1 + 1e-6
    assert block.dt_rank == 2 and block.d_inner == 64


def test_scan_forms_agree_inside_the_block() -> None:
    torch.manual_seed(1)
    block = ResidualMamba(8, d_state=4)
    x = torch.randn(2, 70, 8)
    outs = {}
    for method in ("reference", "loop", "chunked"):
        block.mamba.scan_method = method
        outs[method] = block(x)
    torch.testing.assert_close(outs["loop"], outs["reference"], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(outs["chunked"], outs["reference"], rtol=1e-4, atol=1e-5)


def test_causal_depthwise_conv_matches_conv1d() -> None:
    gen = torch.Generator().manual_seed(2)
    u = torch.randn(2, 6, 30, generator=gen)
    weight, bias = torch.randn(6, 1, 4, generator=gen), torch.randn(6, generator=gen)
    expected = F.conv1d(u, weight, bias, padding=3, groups=6)[..., :30]
    torch.testing.assert_close(causal_depthwise_conv1d(u, weight, bias), expected)


def test_scan_orders_visit_pixels_as_named() -> None:
    h, w = 3, 4
    grid = torch.arange(h * w, dtype=torch.float32).reshape(1, 1, h, w)  # value = i * w + j
    row = [i * w + j for i in range(h) for j in range(w)]
    col = [i * w + j for j in range(w) for i in range(h)]
    expected = {"row": row, "row_reverse": row[::-1], "col": col, "col_reverse": col[::-1]}
    for order in SCAN_ORDERS:
        seq = flatten_2d(grid, order)
        assert seq[0, :, 0].tolist() == expected[order]
        torch.testing.assert_close(unflatten_2d(seq, order, h, w), grid)
    with pytest.raises(InputError, match="order"):
        flatten_2d(grid, "diagonal")


def test_mamba2d_row_order_is_causal_in_raster_order() -> None:
    torch.manual_seed(3)
    block = Mamba2D(8, orders=("row",), d_state=4)
    x = torch.randn(1, 8, 5, 6)
    y = block(x)
    assert y.shape == x.shape
    x2 = x.clone()
    x2[:, :, 2, 3] += 1.0
    changed = (block(x2) - y).abs().amax(1)[0] > 1e-6  # (h, w)
    flat = changed.flatten()
    assert not flat[: 2 * 6 + 3].any() and flat[2 * 6 + 3 :].any()
    with pytest.raises(InputError, match="orders"):
        Mamba2D(8, orders=("spiral",))
