"""The projection's fast paths on the host: problems given as numpy arrays solved by the C++
kernel's plain C entries (one ctypes call, no jitted dispatch), or by DAQP where the kernel is not
built. Each returns None where the jitted path of :func:`cbfrl.project` must decide (another shape,
an input that fails a check, an empty set). Used by :func:`cbfrl.project` and the safety filter of
:mod:`cbfrl.wrappers`, the same solve as the jitted path.
"""

from __future__ import annotations

import math
import threading
from typing import cast

import jax
import jax.numpy as jnp
import numpy as np

from cbfrl import _native
from cbfrl._active_set import NATIVE_MAX_DIM, TOLERANCES
from cbfrl._qp import Problem, Projection, project_jit
from cbfrl.cache import usable_cpus

_DAQP_INF = 1e30
_DAQP_SETTINGS = {"primal_tol": 1e-12}
_EYE: dict[int, np.ndarray] = {}
_EPS64 = float(np.finfo(np.float64).eps)


def project_one(u_hat, A, b, lo, hi, margin: float = 0.0) -> Projection | None:
    """One problem given as numpy (or lists), ``û: (d,)``, ``A: (m, d)``, ``b: (m,)``, solved on
    the host without a jitted call (whose dispatch, tens of µs, would be the whole cost of one
    small problem): by the C++ kernel's single-problem entry where it is built (the same solve as
    the batched kernel, with the checks and the record in C: one ctypes call), else by DAQP.
    ``margin`` first tightens each row to ``b_j − margin·‖a_j‖₁`` (the safety filter's allowance
    for rounding). Returns numpy arrays, or None to take the general path: other shapes, any input
    that fails a check (the general path names it), or an empty set (the general path computes the
    least-violation point)."""
    one = _native.one()
    if one is None:
        if margin:
            b = np.asarray(b, np.float64) - np.abs(np.asarray(A, np.float64)).sum(axis=-1) * margin
        return _one_daqp(u_hat, A, b, lo, hi)
    out = _kernel_one(one, u_hat, A, b, lo, hi, margin, False)
    if out is None:
        return None
    d, m = len(u_hat), len(b)
    dtype = _result_dtype(u_hat, A, b)
    # scalars as numpy scalars (immutable, a tenth of a 0-d array's cost)
    return Projection(
        u=out[:d].astype(dtype),
        correction=cast(np.ndarray, dtype.type(out[d])),
        violation=cast(np.ndarray, dtype.type(out[d + 1])),
        feasible=cast(np.ndarray, np.True_),
        active=out[d + 2 : d + 2 + m].astype(bool),
    )


def filter_one(u_hat, A, b, lo, hi, margin: float, f32: bool) -> tuple[np.ndarray, list[float]] | None:
    """The safety filter's call at every step: ``(u, record)`` of :func:`project_one` with
    the rows tightened by ``margin`` and, where the kernel is built, the filter's record of the
    executed action (u rounded to float32 when ``f32``) against the given rows: ``(max_j a_j·ũ −
    b_j, ‖ũ − clip(û)‖, ‖clip(û) − û‖)``; None without the kernel or where the general path must
    decide (the filter then computes both itself)."""
    one = _native.one()
    out = None if one is None else _kernel_one(one, u_hat, A, b, lo, hi, margin, f32)
    if out is None:
        return None
    d, m = len(u_hat), len(b)
    return out[:d].copy(), out[d + 2 + m : d + 5 + m].tolist()


def project_batch(u_hat, A, b, lo, hi, boxed: bool) -> Projection | None:
    """A float64 batch given as numpy (checked), solved on the host by the kernel's batch entry:
    the jitted path's solve (the same points, bit for bit) with the record computed in C, on every
    core. Copying the inputs into XLA's buffers (numpy's memory is copied where it is not 64-byte
    aligned) cost more than the solve at (8, 20). The empty sets' least-violation points come from
    the jitted path. None to take the jitted path: no kernel, float32, float64 switched off in JAX
    (that path then computes in float32), and the shapes where it does not call the kernel (one
    action dimension or one row: closed forms) or beyond the kernel's action dimensions (d > 16)."""
    entry = _native.batch()
    if entry is None or _result_dtype(u_hat, A, b) != np.float64 or not jax.config.read("jax_enable_x64"):
        return None
    d, m = u_hat.shape[-1], A.shape[-2]
    if d < 2 or m < 2 or d > NATIVE_MAX_DIM:
        return None
    batch = np.broadcast_shapes(u_hat.shape[:-1], A.shape[:-2], b.shape[:-1], lo.shape[:-1], hi.shape[:-1])
    n = math.prod(batch)

    def flat(x, tail):
        return np.ascontiguousarray(np.broadcast_to(x, (*batch, *tail)), np.float64).reshape(n, *tail)

    u0, A0, b0, lo0, hi0 = flat(u_hat, (d,)), flat(A, (m, d)), flat(b, (m,)), flat(lo, (d,)), flat(hi, (d,))
    u, correction, violation = np.empty((n, d)), np.empty(n), np.empty(n)
    active, infeasible = np.empty((n, m), np.int8), np.empty(n, np.int32)
    pointers = [x.ctypes.data for x in (u0, lo0, hi0, b0, A0)]
    outputs = [x.ctypes.data for x in (u, correction, violation, active, infeasible)]
    if entry(_FACTORS.ctypes.data, n, m, d, int(boxed), *pointers, usable_cpus(), *outputs):
        return None
    empty = np.flatnonzero(infeasible)
    if empty.size:  # the least-violation points, and their records, from the jitted path
        sub = project_jit(Problem(*(jnp.asarray(x[empty]) for x in (u0, A0, b0, lo0, hi0))), boxed=boxed)
        u[empty], correction[empty], violation[empty] = (
            np.asarray(sub.u),
            np.asarray(sub.correction),
            np.asarray(sub.violation),
        )
        active[empty] = np.asarray(sub.active)
    return Projection(
        u=u.reshape(*batch, d),
        correction=correction.reshape(batch),
        violation=violation.reshape(batch),
        feasible=(infeasible == 0).reshape(batch),
        active=active.view(bool).reshape(*batch, m),
    )


_FACTORS = np.asarray(TOLERANCES, np.float64)


class _Buffers(threading.local):
    """Per thread: the kernel's input and output buffers and their addresses, grown on demand."""

    size = -1
    rows = -1


_buffers = _Buffers()
_NO_LOWER, _NO_UPPER = np.asarray(-np.inf), np.asarray(np.inf)
_RESULT_DTYPE: dict[tuple, np.dtype] = {}


def _result_dtype(u_hat, A, b) -> np.dtype:
    """The inputs' float precision (lists and ints give float64), as the jitted path keeps it."""
    key = (getattr(u_hat, "dtype", None), getattr(A, "dtype", None), getattr(b, "dtype", None))
    dtype = _RESULT_DTYPE.get(key)
    if dtype is None:
        dtype = _RESULT_DTYPE[key] = np.result_type(*(t or np.float64 for t in key), np.float32)
    return dtype


def _kernel_one(one, u_hat, A, b, lo, hi, margin: float, f32: bool) -> np.ndarray | None:
    """Check the shapes, fill the buffer, call the kernel: its output buffer, or None."""
    try:
        u0, A0, b0 = np.asarray(u_hat), np.asarray(A), np.asarray(b)
        lo0 = _NO_LOWER if lo is None else np.asarray(lo)
        hi0 = _NO_UPPER if hi is None else np.asarray(hi)
    except (TypeError, ValueError):
        return None
    if u0.ndim != 1 or b0.ndim != 1 or A0.ndim != 2:
        return None
    d, m = u0.shape[0], b0.shape[0]
    if A0.shape != (m, d) or not 1 <= d <= NATIVE_MAX_DIM:
        return None
    if lo0.shape not in ((), (d,)) or hi0.shape not in ((), (d,)):
        return None
    kinds = "fiub"  # numbers (the general path names anything else)
    if not (u0.dtype.kind in kinds and A0.dtype.kind in kinds and b0.dtype.kind in kinds):
        return None
    if not (lo0.dtype.kind in kinds and hi0.dtype.kind in kinds):
        return None
    buf = _buffers
    if buf.size < d or buf.rows < m:
        buf.size, buf.rows = max(d, buf.size, 8), max(m, buf.rows, 32)
        buf.inp = np.zeros(5 + buf.size * (buf.rows + 3) + buf.rows)
        buf.out = np.zeros(buf.size + 5 + buf.rows)
        buf.inp[:3] = TOLERANCES
        buf.pin, buf.pout = buf.inp.ctypes.data, buf.out.ctypes.data
    inp = buf.inp
    inp[3] = margin
    inp[4] = f32
    inp[5 : 5 + d] = u0
    inp[5 + d : 5 + 2 * d] = lo0
    inp[5 + 2 * d : 5 + 3 * d] = hi0
    inp[5 + 3 * d : 5 + 3 * d + m] = b0
    inp[5 + 3 * d + m : 5 + 3 * d + m + m * d] = A0.reshape(-1)
    return None if one(buf.pin, m, d, buf.pout) else buf.out


def _one_daqp(u_hat, A, b, lo, hi) -> Projection | None:
    """:func:`project_one` by DAQP (an exact dual active-set method in C), where the kernel
    is not built. Written for the overhead of a call, the whole cost at these sizes: the checks
    and the record run on Python floats (a numpy operation on a small array costs some thirty
    times a Python float operation), and only the product ``A u`` is left to numpy."""
    import daqp

    try:
        # copies: DAQP needs writable, C-contiguous buffers (np.asarray of a JAX array is read-only)
        u0, A0, b0 = np.array(u_hat, np.float64), np.array(A, np.float64, order="C"), np.array(b, np.float64)
    except (TypeError, ValueError):
        return None
    if u0.ndim != 1 or b0.ndim != 1:
        return None
    d, m = u0.shape[0], b0.shape[0]
    if d == 0 or A0.shape != (m, d):
        return None
    ul, bl = u0.tolist(), b0.tolist()
    # a finite sum proves every entry finite (an overflowing one takes the general path, which
    # looks entry by entry); b = +inf is a row left out, as ±inf in the bounds is a bound left out
    if not (math.isfinite(sum(ul)) and math.isfinite(float(A0.sum())) and all(-math.inf < v for v in bl)):
        return None
    bounds = []
    for x, default in ((lo, -math.inf), (hi, math.inf)):
        if x is None:
            bounds.append([default] * d)
            continue
        try:
            x = np.asarray(x, np.float64)
        except (TypeError, ValueError):
            return None
        if x.shape == ():
            bounds.append([float(x)] * d)
        elif x.shape == (d,):
            bounds.append(x.tolist())
        else:
            return None
    lol, hil = bounds
    # (a NaN fails every comparison)
    if not all(l <= h and l < math.inf and h > -math.inf for l, h in zip(lol, hil, strict=True)):
        return None
    H = _EYE.get(d)
    if H is None:
        H = _EYE[d] = np.eye(d)
    x, _, flag, _ = daqp.solve(
        H,
        -u0,
        A0,
        np.array([min(h, _DAQP_INF) for h in hil] + [min(v, _DAQP_INF) for v in bl]),
        np.array([max(l, -_DAQP_INF) for l in lol] + [-_DAQP_INF] * m),
        **_DAQP_SETTINGS,
    )
    if flag != 1:
        return None
    # the bounds hold exactly, as on the jitted path
    xl = [min(max(v, l), h) for v, l, h in zip(x.tolist(), lol, hil, strict=True)]
    x = np.array(xl)
    residual = (A0 @ x - b0).tolist()
    finite_b = [abs(v) for v in bl if v < math.inf]
    scale = 1.0 + max(max(map(abs, ul)), max(finite_b, default=0.0))
    tol = 1e4 * _EPS64 * scale
    dtype = _result_dtype(u_hat, A, b)
    return Projection(
        u=x.astype(dtype, copy=False),
        correction=np.asarray(math.sqrt(sum((p - q) ** 2 for p, q in zip(xl, ul, strict=True))), dtype),
        violation=np.asarray(max([0.0, *residual]), dtype),
        feasible=cast(np.ndarray, np.True_),
        active=np.array(
            [abs(r) <= tol * (1 + math.hypot(*row)) for r, row in zip(residual, A0.tolist(), strict=True)], bool
        ),
    )
