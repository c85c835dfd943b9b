"""Selective scan (the SSM of Mamba): a readable reference and fast forms behind one function.

Dimension letters: ``b`` batch, ``d`` channels (``dim``), ``n`` state size, ``l`` sequence.

The recurrence, per batch element, channel ``d`` and state ``n``::

    x_t = exp(delta_t * A) * x_{t-1} + delta_t * B_t * u_t
    y_t = sum_n C_t * x_t + D * u_t            (then y_t * silu(z_t) when z is given)

Forms of the linear recurrence ``h_t = a_t * h_{t-1} + b_t`` (``a``, ``b`` of shape (l, m)):

- ``"reference"``: a plain Python loop recorded by autograd (slow, obviously right; tests).
- ``"loop"``: the same loop without autograd, one fused ``addcmul`` per step on a contiguous
  (m,) slice, inside a custom ``autograd.Function`` whose backward is the same loop run in
  reverse. Any device.
- ``"chunked"``: chunks of ``CHUNK`` steps scanned in parallel (Hillis-Steele, log2 CHUNK
  vectorised steps), then a short loop carrying states across chunks. Few, large kernels:
  the form for accelerators. Same custom backward.
- ``"fused"``: the whole selective scan, forward and backward, in the Rust engine
  (:mod:`fsfnet.models.fused_scan`), CPU tensors only: one pass per sequence with the states
  in cache, where the forms above build ``(l, b, d, n)`` tensors. Fastest on the CPU (see
  ``benchmarks/bench_scan.py``).
- ``"mamba_ssm"``: the fused CUDA kernel of the ``mamba_ssm`` package when importable.

``method="auto"`` picks ``mamba_ssm`` or ``chunked`` on CUDA and ``fused`` on the CPU.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, overload

import torch
import torch.nn.functional as F
from torch import Tensor

from fsfnet.errors import InputError
from fsfnet.models.fused_scan import fused_scan, group_major

try:  # optional fused kernel; never required
    from mamba_ssm.ops.selective_scan_interface import (
        selective_scan_fn as _mamba_ssm_scan,
    )
except ImportError:  # pragma: no cover - depends on the environment
    _mamba_ssm_scan = None

METHODS = ("auto", "reference", "loop", "chunked", "fused", "mamba_ssm")
CHUNK = 64  # chunk length of the parallel form: log2(64) = 6 vectorised steps per chunk


@overload
def selective_scan(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None = ...,
    z: Tensor | None = ...,
    delta_bias: Tensor | None = ...,
    delta_softplus: bool = ...,
    return_last_state: Literal[False] = ...,
    method: str = ...,
) -> Tensor: ...


@overload
def selective_scan(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None = ...,
    z: Tensor | None = ...,
    delta_bias: Tensor | None = ...,
    delta_softplus: bool = ...,
    *,
    return_last_state: Literal[True],
    method: str = ...,
) -> tuple[Tensor, Tensor]: ...


def selective_scan(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None = None,
    z: Tensor | None = None,
    delta_bias: Tensor | None = None,
    delta_softplus: bool = False,
    return_last_state: bool = False,
    method: str = "auto",
) -> Tensor | tuple[Tensor, Tensor]:
    """Selective scan with the interface of ``mamba_ssm.selective_scan_fn``.

    Args:
        u, delta, z: ``(batch, dim, L)``.
        A: ``(dim, N)``, real (negative for a stable recurrence).
        B, C: each either ``(dim, N)`` (fixed, shared by the batch and every step),
            ``(batch, N, L)`` (input-dependent, shared by the channels) or
            ``(batch, G, N, L)`` (input-dependent per group: channel ``d`` reads group
            ``d // (dim / G)``, ``G`` dividing ``dim``).
        D, delta_bias: ``(dim,)``.
        delta_softplus: apply softplus to ``delta + delta_bias``.
        return_last_state: also return the state after the last step, float32
            ``(batch, dim, N)``, from which :func:`selective_state_update` continues.
        method: one of :data:`METHODS`; ``"auto"`` dispatches by device.

    Returns:
        ``y`` of shape ``(batch, dim, L)`` in the dtype of ``u``, or ``(y, last_state)``.
    """
    _check_shapes(u, delta, A, B, C, D, z, delta_bias)
    method = resolve_method(method, u.device)
    if method == "mamba_ssm":
        return _mamba_ssm_scan(
            u, delta, A, B, C, D, z, delta_bias, delta_softplus, return_last_state
        )
    dtype = u.dtype
    if method == "fused":
        batch, dim, length = u.shape
        y, last = fused_scan(
            u.transpose(1, 2),  # (b, l, d): a view where u came channels last
            delta.transpose(1, 2),
            A,
            group_major(B, dim, batch, length),
            group_major(C, dim, batch, length),
            D,
            None if z is None else z.transpose(1, 2),
            delta_bias,
            delta_softplus,
            return_last_state,
        )
        y = y.transpose(1, 2).to(dtype)  # (b, d, l)
        return y if last is None else (y, last)  # the last state exactly when asked for
    u, delta = u.float(), _step_sizes(delta, delta_bias, delta_softplus)
    # Time-major layout so that every step touches one contiguous (b * d * n) slice.
    delta_t = delta.permute(2, 0, 1).unsqueeze(-1)  # (l, b, d, 1)
    decay = torch.exp(delta_t * A.float())  # (l, b, d, n)
    drive = (delta * u).permute(2, 0, 1).unsqueeze(-1) * _time_major(B, u.shape[1])
    states = linear_scan(decay, drive, method)  # (l, b, d, n)
    y = _skip_and_gate(_read_out(states, C), u, D, z).to(dtype)  # (b, d, l)
    return (y, states[-1]) if return_last_state else y


def selective_state_update(
    state: Tensor,
    x: Tensor,
    dt: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None = None,
    z: Tensor | None = None,
    dt_bias: Tensor | None = None,
    dt_softplus: bool = False,
) -> Tensor:
    """One step of the scan from a cached state, as ``mamba_ssm``'s
    ``selective_state_update``: ``state`` float32 ``(batch, dim, N)`` is updated in place.

    ``x``, ``dt``, ``z``: ``(batch, dim)``; ``A``: ``(dim, N)``; ``B``, ``C``: ``(batch, N)``
    or ``(batch, G, N)``; ``D``, ``dt_bias``: ``(dim,)``. Returns ``y`` ``(batch, dim)``.
    """
    if state.ndim != 3 or tuple(state.shape[1:]) != tuple(A.shape):
        raise InputError(
            f"state must be (batch, dim, N) = (batch, {tuple(A.shape)}), got {tuple(state.shape)}"
        )
    delta = _step_sizes(dt, dt_bias, dt_softplus)
    dim = x.shape[1]
    b_step = _time_major(B[..., None], dim)[0]  # (batch, dim or 1, N)
    c_step = _time_major(C[..., None], dim)[0]
    state.mul_(torch.exp(delta[..., None] * A.float()))
    state.add_(delta[..., None] * x.float()[..., None] * b_step)
    return _skip_and_gate((state * c_step).sum(-1), x.float(), D, z).to(x.dtype)


def _per_channel(vector: Tensor, like: Tensor) -> Tensor:
    """A ``(dim,)`` vector shaped to broadcast along axis 1 of ``like`` (b, dim, ...)."""
    return vector.float().reshape(-1, *[1] * (like.ndim - 2))


def _step_sizes(delta: Tensor, bias: Tensor | None, softplus: bool) -> Tensor:
    """``delta + bias``, through softplus when asked, in float32."""
    delta = delta.float()
    if bias is not None:
        delta = delta + _per_channel(bias, delta)
    return F.softplus(delta) if softplus else delta


def _skip_and_gate(y: Tensor, u: Tensor, D: Tensor | None, z: Tensor | None) -> Tensor:
    """``(y + D u) * silu(z)``, each part where given."""
    if D is not None:
        y = y + u * _per_channel(D, u)
    if z is not None:
        y = y * F.silu(z.float())
    return y


def _read_out(states: Tensor, C: Tensor) -> Tensor:
    """``y[b, d, l] = sum_n states[l, b, d, n] * C`` for the three forms of ``C``."""
    C = C.float()
    if C.ndim == 2:
        return torch.einsum("lbdn,dn->bdl", states, C)
    if C.ndim == 3:
        return torch.einsum("lbdn,bnl->bdl", states, C)
    per_channel = C.repeat_interleave(states.shape[2] // C.shape[1], dim=1)  # (b, d, n, l)
    return torch.einsum("lbdn,bdnl->bdl", states, per_channel)


def _time_major(BC: Tensor, dim: int) -> Tensor:
    """B or C as a float32 factor broadcasting against ``(l, b, d, n)`` states."""
    BC = BC.float()
    if BC.ndim == 2:  # (d, n): fixed
        return BC[None, None]
    if BC.ndim == 3:  # (b, n, l): shared by the channels
        return BC.permute(2, 0, 1).unsqueeze(2)  # (l, b, 1, n)
    per_channel = BC.repeat_interleave(dim // BC.shape[1], dim=1)  # (b, G, n, l) -> (b, d, n, l)
    return per_channel.permute(3, 0, 1, 2)  # (l, b, d, n)


def selective_scan_ref(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None = None,
    z: Tensor | None = None,
    delta_bias: Tensor | None = None,
    delta_softplus: bool = False,
) -> Tensor:
    """The sequential recurrence written out step by step (the reference of the tests)."""
    y = selective_scan(u, delta, A, B, C, D, z, delta_bias, delta_softplus, method="reference")
    assert isinstance(y, Tensor)
    return y


def resolve_method(method: str, device: torch.device) -> str:
    """The scan form ``method`` stands for on ``device`` (``"auto"`` resolved)."""
    if method not in METHODS:
        raise InputError(f"method must be one of {METHODS}, got {method!r}")
    if method == "auto":
        if device.type == "cuda":
            return "mamba_ssm" if _mamba_ssm_scan is not None else "chunked"
        return "fused"
    if method == "fused" and device.type != "cpu":
        raise InputError(f"method 'fused' runs on CPU tensors, got a {device.type} tensor")
    if method == "mamba_ssm" and (_mamba_ssm_scan is None or device.type != "cuda"):
        raise InputError("method 'mamba_ssm' needs the mamba_ssm package and a CUDA tensor")
    return method


def linear_scan(a: Tensor, b: Tensor, method: str = "loop") -> Tensor:
    """States of ``h_t = a_t * h_{t-1} + b_t`` with ``h_{-1} = 0``, scanned along dim 0.

    ``a`` and ``b`` have the same shape ``(l, ...)``; returns ``h`` of that shape.
    """
    if method == "reference":
        return _reference_scan(a, b)
    if method not in _KERNELS:
        raise InputError(f"linear_scan method must be reference, loop or chunked, got {method!r}")
    return _LinearScan.apply(a, b, method)


def _reference_scan(a: Tensor, b: Tensor) -> Tensor:
    h = torch.zeros_like(b[0])
    states = []
    for a_t, b_t in zip(a.unbind(0), b.unbind(0), strict=True):  # unbind: O(L) backward
        h = a_t * h + b_t
        states.append(h)
    return torch.stack(states)


@torch.no_grad()
def _loop_kernel(a: Tensor, b: Tensor) -> Tensor:
    length = a.shape[0]
    a, b = a.reshape(length, -1).contiguous(), b.reshape(length, -1).contiguous()
    h = torch.empty_like(b)
    h[0] = b[0]
    # Row views made once (unbind) rather than indexed per step: cheaper at small widths.
    a_rows, b_rows, h_rows = a.unbind(0), b.unbind(0), h.unbind(0)
    for t in range(1, length):
        torch.addcmul(b_rows[t], a_rows[t], h_rows[t - 1], out=h_rows[t])
    return h


@torch.no_grad()
def _loop_backward(a: Tensor, h: Tensor, grad_h: Tensor) -> tuple[Tensor, Tensor]:
    length = a.shape[0]
    a, h = a.reshape(length, -1), h.reshape(length, -1)
    grad_h = grad_h.reshape(length, -1).contiguous()
    grad_b = torch.empty_like(grad_h)
    grad_b[-1] = grad_h[-1]
    a_rows, g_rows, gb_rows = a.unbind(0), grad_h.unbind(0), grad_b.unbind(0)
    for t in range(length - 2, -1, -1):
        torch.addcmul(g_rows[t], a_rows[t + 1], gb_rows[t + 1], out=gb_rows[t])
    grad_a = torch.empty_like(grad_b)
    grad_a[0] = 0.0
    torch.mul(grad_b[1:], h[:-1], out=grad_a[1:])
    return grad_a, grad_b


def _reversed_backward(
    kernel: Callable[[Tensor, Tensor], Tensor], a: Tensor, h: Tensor, grad_h: Tensor
) -> tuple[Tensor, Tensor]:
    """The backward recurrence as a forward scan over the flipped sequence."""
    a_next = torch.cat([a[1:], torch.zeros_like(a[:1])])  # a[t + 1], 0 past the end
    grad_b = kernel(a_next.flip(0), grad_h.flip(0)).flip(0).reshape(a.shape)
    h_prev = torch.cat([torch.zeros_like(h[:1]), h[:-1]])
    return grad_b * h_prev, grad_b


@torch.no_grad()
def _chunked_kernel(a: Tensor, b: Tensor) -> Tensor:
    length = a.shape[0]
    a, b = a.reshape(length, -1), b.reshape(length, -1)
    chunks = -(-length // CHUNK)
    pad = chunks * CHUNK - length
    if pad:  # padded steps (a = 1, b = 0) come last and are dropped
        a = torch.cat([a, a.new_ones(pad, a.shape[1])])
        b = torch.cat([b, b.new_zeros(pad, b.shape[1])])
    a = a.reshape(chunks, CHUNK, -1)  # (c, k, m)
    h = b.reshape(chunks, CHUNK, -1)
    # Hillis-Steele inclusive scan inside every chunk: after it, h is the state from a zero
    # start at the chunk's beginning and a the product of the decays since that beginning.
    step = 1
    while step < CHUNK:
        h = torch.cat([h[:, :step], torch.addcmul(h[:, step:], a[:, step:], h[:, :-step])], 1)
        a = torch.cat([a[:, :step], a[:, step:] * a[:, :-step]], 1)
        step *= 2
    # Carry the true state into each chunk (a short loop over chunks, small tensors).
    carry = torch.zeros_like(h[:, 0])  # (c, m): state entering each chunk
    for c in range(1, chunks):
        carry[c] = torch.addcmul(h[c - 1, -1], a[c - 1, -1], carry[c - 1])
    h = torch.addcmul(h, a, carry[:, None])
    return h.reshape(chunks * CHUNK, -1)[:length]


_KERNELS: dict[str, Callable[[Tensor, Tensor], Tensor]] = {
    "loop": _loop_kernel,
    "chunked": _chunked_kernel,
}


class _LinearScan(torch.autograd.Function):
    """``h_t = a_t h_{t-1} + b_t``; backward is the same recurrence run in reverse:
    ``g_b[t] = g_h[t] + a[t+1] g_b[t+1]`` and ``g_a[t] = g_b[t] h[t-1]``."""

    @staticmethod
    def forward(ctx, a: Tensor, b: Tensor, method: str) -> Tensor:
        h = _KERNELS[method](a, b).reshape(b.shape)
        ctx.save_for_backward(a, h)
        ctx.method = method
        return h

    @staticmethod
    def backward(ctx, grad_h: Tensor) -> tuple[Tensor, Tensor, None]:
        a, h = ctx.saved_tensors
        if ctx.method == "loop":
            grad_a, grad_b = _loop_backward(a, h, grad_h)
        else:
            grad_a, grad_b = _reversed_backward(_KERNELS[ctx.method], a, h, grad_h)
        return grad_a.reshape(a.shape), grad_b.reshape(a.shape), None


def _check_shapes(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None,
    z: Tensor | None,
    delta_bias: Tensor | None,
) -> None:
    if u.ndim != 3:
        raise InputError(f"u must be (batch, dim, L), got shape {tuple(u.shape)}")
    batch, dim, length = u.shape
    if A.ndim != 2 or A.shape[0] != dim:
        raise InputError(f"A must be (dim={dim}, N), got shape {tuple(A.shape)}")
    state = A.shape[1]
    for name, BC in (("B", B), ("C", C)):
        forms = {2: (dim, state), 3: (batch, state, length)}
        if BC.ndim == 4:
            groups = BC.shape[1]
            if groups < 1 or dim % groups:
                raise InputError(f"{name}: the groups G = {groups} must divide dim = {dim}")
            forms[4] = (batch, groups, state, length)
        if tuple(BC.shape) != forms.get(BC.ndim):
            raise InputError(
                f"{name} must be (dim, N) = {(dim, state)}, (batch, N, L) = "
                f"{(batch, state, length)} or (batch, G, N, L), got {tuple(BC.shape)}"
            )
    expected = {
        "delta": (delta, (batch, dim, length)),
        "D": (D, (dim,)),
        "z": (z, (batch, dim, length)),
        "delta_bias": (delta_bias, (dim,)),
    }
    for name, (tensor, shape) in expected.items():
        if tensor is not None and tuple(tensor.shape) != shape:
            raise InputError(f"{name} must have shape {shape}, got {tuple(tensor.shape)}")
