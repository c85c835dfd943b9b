"""Selective scan: every form equals the recurrence written out in NumPy, values and grads."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fsfnet.errors import InputError
from fsfnet.models import scan
from fsfnet.models.scan import linear_scan, resolve_method, selective_scan


def _numpy_selective_scan(u, delta, A, B, C, D, z, delta_bias):
    """x_t = exp(delta_t A) x_{t-1} + delta_t B_t u_t; y_t = C_t x_t + D u_t; y *= silu(z)."""
    u, delta, A, B, C, D, z, bias = (
        t.detach().double().numpy() for t in (u, delta, A, B, C, D, z, delta_bias)
    )
    delta = np.log1p(np.exp(delta + bias[:, None]))  # softplus
    batch, dim, length = u.shape
    y = np.zeros((batch, dim, length))
    for b in range(batch):
        x = np.zeros((dim, A.shape[1]))
        for t in range(length):
            x = (
                np.exp(delta[b, :, t, None] * A) * x
                + delta[b, :, t, None] * B[b, None, :, t] * u[b, :, t, None]
            )
            y[b, :, t] = x @ C[b, :, t] + D * u[b, :, t]
    return y * z / (1 + np.exp(-z))


def _inputs(batch=2, dim=3, state=4, length=150, seed=0):
    gen = torch.Generator().manual_seed(seed)
    u = torch.randn(batch, dim, length, generator=gen)
    delta = torch.randn(batch, dim, length, generator=gen)
    A = -torch.rand(dim, state, generator=gen) * 4
    B = torch.randn(batch, state, length, generator=gen)
    C = torch.randn(batch, state, length, generator=gen)
    D = torch.randn(dim, generator=gen)
    z = torch.randn(batch, dim, length, generator=gen)
    bias = torch.randn(dim, generator=gen) * 0.5
    return u, delta, A, B, C, D, z, bias


@pytest.mark.parametrize("method", ["reference", "loop", "chunked"])
def test_values_equal_numpy_recurrence(method: str) -> None:
    u, delta, A, B, C, D, z, bias = _inputs()  # L = 150 crosses two chunk boundaries
    y = selective_scan(u, delta, A, B, C, D, z, bias, delta_softplus=True, method=method)
    expected = _numpy_selective_scan(u, delta, A, B, C, D, z, bias)
    assert y.shape == u.shape and y.dtype == torch.float32
    np.testing.assert_allclose(y.numpy(), expected, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("method", ["loop", "chunked"])
def test_gradients_equal_reference_autograd(method: str) -> None:
    inputs = _inputs(length=70, seed=1)
    grads = {}
    for form in ("reference", method):
        leaves = [t.clone().requires_grad_(True) for t in inputs]
        y = selective_scan(*leaves, delta_softplus=True, method=form)
        weights = torch.linspace(-1, 1, y.numel()).reshape(y.shape)
        (y * weights).sum().backward()
        grads[form] = [t.grad for t in leaves]
    for ref, got in zip(grads["reference"], grads[method], strict=True):
        torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("length", [1, 2, 63, 64, 65, 130])
@pytest.mark.parametrize("method", ["loop", "chunked"])
def test_linear_scan_any_length(method: str, length: int) -> None:
    gen = torch.Generator().manual_seed(length)
    a = torch.rand(length, 3, 2, generator=gen)
    b = torch.randn(length, 3, 2, generator=gen)
    expected = np.zeros((length, 3, 2))
    h = np.zeros((3, 2))
    for t in range(length):
        h = a[t].double().numpy() * h + b[t].double().numpy()
        expected[t] = h
    np.testing.assert_allclose(linear_scan(a, b, method).numpy(), expected, rtol=1e-5, atol=1e-5)


def test_auto_dispatch_and_errors() -> None:
    assert resolve_method("auto", torch.device("cpu")) == "loop"
    with pytest.raises(InputError, match="method"):
        resolve_method("fast", torch.device("cpu"))
    if scan._mamba_ssm_scan is None:
        with pytest.raises(InputError, match="mamba_ssm"):
            resolve_method("mamba_ssm", torch.device("cpu"))
    u, delta, A, B, C, *_ = _inputs(length=5)
    with pytest.raises(InputError, match="B must have shape"):
        selective_scan(u, delta, A, B[:, :2], C)
    with pytest.raises(InputError, match="A must be"):
        selective_scan(u, delta, A[:2], B, C)
