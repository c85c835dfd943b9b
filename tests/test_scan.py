"""Selective scan: every form equals the recurrence written out in NumPy, values and grads."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fsfnet.errors import InputError
from fsfnet.models import scan
from fsfnet.models.scan import linear_scan, resolve_method, selective_scan


def _per_channel(BC: np.ndarray, batch: int, dim: int, length: int) -> np.ndarray:
    """B or C of any of mamba_ssm's forms as (batch, dim, N, L), one entry per channel."""
    if BC.ndim == 2:  # (dim, N), fixed
        return np.broadcast_to(BC[None, :, :, None], (batch, dim, BC.shape[1], length))
    if BC.ndim == 3:  # (batch, N, L)
        return np.broadcast_to(BC[:, None], (batch, dim, *BC.shape[1:]))
    group_of = [d * BC.shape[1] // dim for d in range(dim)]  # (batch, G, N, L)
    return BC[:, group_of]


def _numpy_selective_scan(u, delta, A, B, C, D, z, delta_bias, last_state=False):
    """x_t = exp(delta_t A) x_{t-1} + delta_t B_t u_t; y_t = C_t x_t + D u_t; y *= silu(z)."""
    u, delta, A, B, C, D, z, bias = (
        t.detach().double().numpy() for t in (u, delta, A, B, C, D, z, delta_bias)
    )
    delta = np.log1p(np.exp(delta + bias[:, None]))  # softplus
    batch, dim, length = u.shape
    B, C = (_per_channel(t, batch, dim, length) for t in (B, C))
    y = np.zeros((batch, dim, length))
    states = np.zeros((batch, dim, A.shape[1]))
    for b in range(batch):
        x = np.zeros((dim, A.shape[1]))
        for t in range(length):
            x = (
                np.exp(delta[b, :, t, None] * A) * x
                + delta[b, :, t, None] * B[b, :, :, t] * u[b, :, t, None]
            )
            y[b, :, t] = (x * C[b, :, :, t]).sum(-1) + D * u[b, :, t]
        states[b] = x
    y = y * z / (1 + np.exp(-z))
    return (y, states) if last_state else y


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


@pytest.mark.parametrize("method", ["reference", "loop", "chunked", "fused"])
def test_values_equal_numpy_recurrence(method: str) -> None:
    u, delta, A, B, C, D, z, bias = _inputs()  # L = 150 crosses two chunk boundaries
    y = selective_scan(u, delta, A, B, C, D, z, bias, delta_softplus=True, method=method)
    expected = _numpy_selective_scan(u, delta, A, B, C, D, z, bias)
    assert y.shape == u.shape and y.dtype == torch.float32
    np.testing.assert_allclose(y.numpy(), expected, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("form", ["fixed", "grouped"])
@pytest.mark.parametrize("method", ["reference", "loop", "chunked", "fused"])
def test_mamba_ssm_forms_of_B_and_C_and_the_last_state(method: str, form: str) -> None:
    u, delta, A, _, _, D, z, bias = _inputs(batch=2, dim=6, length=70)
    gen = torch.Generator().manual_seed(5)
    shape = (6, 4) if form == "fixed" else (2, 3, 4, 70)  # (dim, N) or (batch, G, N, L)
    B, C = torch.randn(shape, generator=gen), torch.randn(shape, generator=gen)
    y, state = selective_scan(
        u, delta, A, B, C, D, z, bias, delta_softplus=True, return_last_state=True, method=method
    )
    expected, expected_state = _numpy_selective_scan(u, delta, A, B, C, D, z, bias, True)
    np.testing.assert_allclose(y.numpy(), expected, rtol=1e-4, atol=1e-4)
    assert state.shape == (2, 6, 4) and state.dtype == torch.float32
    np.testing.assert_allclose(state.numpy(), expected_state, rtol=1e-4, atol=1e-4)


def test_stepping_from_the_last_state_continues_the_scan() -> None:
    u, delta, A, B, C, D, z, bias = _inputs(length=9)
    whole = selective_scan(u, delta, A, B, C, D, z, bias, delta_softplus=True)
    _, state = selective_scan(
        *(t[..., :8] for t in (u, delta)),
        A,
        *(t[..., :8] for t in (B, C)),
        D,
        z[..., :8],
        bias,
        delta_softplus=True,
        return_last_state=True,
    )
    step = scan.selective_state_update(
        state, u[..., 8], delta[..., 8], A, B[..., 8], C[..., 8], D, z[..., 8], bias, True
    )
    torch.testing.assert_close(step, whole[..., 8], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("method", ["loop", "chunked", "fused"])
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


@pytest.mark.parametrize("form", ["fixed", "shared", "grouped"])
def test_fused_gradients_of_every_form_and_of_the_last_state(form: str) -> None:
    """The Rust backward, through each form of B and C and through the last state too."""
    u, delta, A, B, C, D, z, bias = _inputs(batch=2, dim=6, length=33, seed=3)
    gen = torch.Generator().manual_seed(7)
    shape = {"fixed": (6, 4), "shared": (2, 4, 33), "grouped": (2, 3, 4, 33)}[form]
    B, C = torch.randn(shape, generator=gen), torch.randn(shape, generator=gen)
    grads = {}
    for method in ("reference", "fused"):
        leaves = [t.clone().requires_grad_(True) for t in (u, delta, A, B, C, D, z, bias)]
        y, last = selective_scan(
            *leaves, delta_softplus=True, return_last_state=True, method=method
        )
        weights = torch.linspace(-1, 1, y.numel()).reshape(y.shape)
        ((y * weights).sum() + (last * last).sum()).backward()
        grads[method] = [t.grad for t in leaves]
    for ref, got in zip(grads["reference"], grads["fused"], strict=True):
        torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-5)


def test_fused_scan_inside_the_mamba_block_matches_the_loop_in_one_and_two_threads() -> None:
    from fsfnet.models.mamba import Mamba

    torch.manual_seed(0)
    block = Mamba(8, d_state=4)
    x = torch.randn(3, 20, 8, requires_grad=True)
    outs = {}
    threads = torch.get_num_threads()
    try:
        for method, count in (("loop", 1), ("fused", 1), ("fused", 2)):
            torch.set_num_threads(count)
            block.scan_method = method
            x.grad = None
            block.zero_grad()
            y = block(x)
            y.square().sum().backward()
            outs[method, count] = (y.detach(), x.grad.clone(), block.A_log.grad.clone())
    finally:
        torch.set_num_threads(threads)
    for got, ref in zip(outs["fused", 1], outs["loop", 1], strict=True):
        torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-5)
    for got, ref in zip(outs["fused", 2], outs["fused", 1], strict=True):
        assert torch.equal(got, ref)  # the thread count changes no bit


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
    assert resolve_method("auto", torch.device("cpu")) == "fused"
    with pytest.raises(InputError, match="CPU tensors"):
        resolve_method("fused", torch.device("meta"))
    with pytest.raises(InputError, match="method"):
        resolve_method("fast", torch.device("cpu"))
    if scan._mamba_ssm_scan is None:
        with pytest.raises(InputError, match="mamba_ssm"):
            resolve_method("mamba_ssm", torch.device("cpu"))
    u, delta, A, B, C, *_ = _inputs(length=5)
    with pytest.raises(InputError, match=r"B must be \(dim, N\)"):
        selective_scan(u, delta, A, B[:, :2], C)
    with pytest.raises(InputError, match="G = 2 must divide dim = 3"):
        selective_scan(u, delta, A, B[:, None].expand(-1, 2, -1, -1), C)
    with pytest.raises(InputError, match="A must be"):
        selective_scan(u, delta, A[:2], B, C)


def test_the_engine_scan_without_the_last_state_gives_the_same_output() -> None:
    from fsfnet import _bevflow

    rng = np.random.default_rng(3)
    u, delta, z = (rng.normal(size=(40, 4, 24)).astype(np.float32) for _ in range(3))
    A = -rng.uniform(0.5, 2.0, size=(24, 8)).astype(np.float32)
    B, C = (rng.normal(size=(40, 4, 1, 8)).astype(np.float32) for _ in range(2))
    for threads in (1, 2):
        y, last = _bevflow.selective_scan_forward(
            u, delta, A, B, C, z=z, delta_softplus=True, threads=threads
        )
        alone, none = _bevflow.selective_scan_forward(
            u, delta, A, B, C, z=z, delta_softplus=True, return_last_state=False, threads=threads
        )
        assert none is None and last is not None
        np.testing.assert_array_equal(alone, y)


def test_the_engine_scan_names_a_bad_argument() -> None:
    from fsfnet import _bevflow

    u = np.zeros((2, 5, 3), np.float32)  # (B, L, D)
    A, BC = -np.ones((3, 4), np.float32), np.zeros((2, 5, 1, 4), np.float32)
    y, last = _bevflow.selective_scan_forward(u, u, A, BC, BC)
    assert y.shape == (2, 5, 3) and last is not None and last.shape == (2, 3, 4)
    with pytest.raises(InputError, match="A: expected"):
        _bevflow.selective_scan_forward(u, u, A[:2], BC, BC)
    with pytest.raises(InputError, match="u: expected a float32 array"):
        _bevflow.selective_scan_forward(u.astype(np.float64), u, A, BC, BC)
    with pytest.raises(InputError, match="z: expected"):
        _bevflow.selective_scan_forward(u, u, A, BC, BC, z=u[:1])
    with pytest.raises(InputError, match="grad_y: expected"):
        _bevflow.selective_scan_backward(u, u, A, BC, BC, u[:, :2])
