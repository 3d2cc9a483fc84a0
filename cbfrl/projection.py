"""Batched safe projections: the CBF-QP of eq (6) and (43), and safe sets for discrete actions.

The continuous problem, for every item of a batch,

    u* = argmin_u ‖u − û‖²   s.t.   A u ≤ b,   lo ≤ u ≤ hi,                     (6), (43)

is solved *exactly* (to rounding) by the cheapest method that is exact for its shape:

* no rows: the box alone, ``clip(û, lo, hi)``;
* one row and no box: the halfspace closed form ``û − max(0, a·û − b)/‖a‖² a``;
* one row and the box: the row's multiplier, found among the 2d breakpoints of the piecewise
  linear ``λ ↦ a·clip(û − λa, lo, hi)`` and then solved exactly on its segment (no iteration);
* one action dimension: an interval, the intersection of the rows' bounds with the box;
* otherwise: a dual active-set method (Goldfarb and Idnani 1983) with the box as ordinary rows.

Why the dual active-set method is exact: it solves the KKT system of a strictly convex QP on a
finite sequence of active sets, each step either adding the most violated row or dropping a row
whose multiplier would turn negative; the dual objective rises strictly, so no active set repeats,
and it stops at the active set whose equality-constrained solution is primal feasible with
multipliers ≥ 0, i.e. the KKT point. With the identity Hessian the null-space step is the
projection of the new row onto the complement of the active rows, computed from the inverse Gram
matrix of the active rows, which each add or drop changes by one rank-1 update (no factorisation).
It has two implementations that take the same steps: on CPU a C++ kernel (``cbfrl/_native``),
one problem at a time on XLA's thread pool, called through XLA's FFI; elsewhere, and where no
compiler is found, a batched JAX solver whose whole batch runs element-wise in one
``lax.while_loop`` that stops as soon as every problem has converged (a batch-level early exit:
random problems need a few steps, not a worst-case count).

Infeasible problems (``A u ≤ b`` and the box have no common point) never produce NaN or raise: the
result is the point of the box that minimises the largest row violation (rows scaled to unit
normals), and among those the one closest to û, with ``feasible=False``. It is the same solver on
the lifted problem ``min ‖u − û‖² + (t + K)²  s.t.  â_j·u − t ≤ b̂_j, box``, which for a large K
returns the lexicographic solution exactly (an exact penalty on a piecewise-linear function).

Shapes follow the broadcasting rule ``û: (..., d)``, ``A: (..., m, d)``, ``b: (..., m)``,
``lo, hi: (...,  d)`` or scalars; leading dimensions broadcast against each other.
"""

from __future__ import annotations

import math
import threading
from functools import partial, reduce
from typing import Literal, NamedTuple, cast

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from cbfrl import _native
from cbfrl._active_set import _NATIVE_MAX_DIM, TOLERANCES, solve
from cbfrl.cache import usable_cpus

Array = jax.Array
ArrayLike = jax.typing.ArrayLike
"""What the public functions take: JAX or numpy arrays, scalars, nested sequences of numbers."""
HostOrDevice = jax.Array | np.ndarray
"""What a result holds: JAX arrays, or numpy arrays where the problem was solved on the host."""

# Problems per chunk of a large batch: a batch that outgrows the cache costs more per problem
# (docs/benchmarks.md), and each chunk gets its own early exit.
CHUNK = 4096
# The exact penalty of the infeasible fallback, relative to the problem's scale.
_INFEASIBLE_PENALTY = 1e6


class Projection(NamedTuple):
    """Result of :func:`project`, batched like the input's leading dimensions."""

    u: HostOrDevice
    """(..., d) the projected action."""
    correction: HostOrDevice
    """(...,) ‖u − û‖, how far the filter moved the action."""
    violation: HostOrDevice
    """(...,) max_j (A u − b)_j⁺ at the returned u (0 when feasible, up to rounding)."""
    feasible: HostOrDevice
    """(...,) bool: the constraint set and the box have a common point."""
    active: HostOrDevice
    """(..., m) bool: rows of A that hold with equality at u (to ~1e4 ulps of the problem's scale)."""


class DiscreteProjection(NamedTuple):
    """Result of :func:`safe_argmax`."""

    action: HostOrDevice
    """(...,) int: argmax of q over the safe actions (the least-unsafe action if none is safe)."""
    feasible: HostOrDevice
    """(...,) bool: at least one action was safe."""
    corrected: HostOrDevice
    """(...,) bool: the projected action differs from the unconstrained argmax."""


# ----------------------------------------------------------------------------------------------
# public API


def project(
    u_hat: ArrayLike,
    A: ArrayLike,
    b: ArrayLike,
    lo: ArrayLike | None = None,
    hi: ArrayLike | None = None,
    *,
    solver: Literal["auto", "jax"] = "auto",
) -> Projection:
    """Project actions onto ``{u : A u ≤ b, lo ≤ u ≤ hi}``, batched and exact.

    ``argmin_u ‖u − û‖²  s.t.  A u ≤ b,  lo ≤ u ≤ hi``                               (6), (43)

    Args:
      u_hat: (..., d) the nominal (RL) actions û.
      A: (..., m, d) constraint rows; m may be 0.
      b: (..., m) right-hand sides; +inf leaves a row out.
      lo: (..., d), a scalar or None (unbounded below); −inf leaves a bound out.
      hi: (..., d), a scalar or None (unbounded above); +inf leaves a bound out.
      solver: the general case's active-set solver: ``"auto"`` runs the C++ kernel on CPU where
        it builds and the JAX one elsewhere; ``"jax"`` always the JAX one (the same method).

    Returns:
      a :class:`Projection` with ``u``, ``correction``, ``violation``, ``feasible``, ``active``.

    Raises:
      ValueError: naming the argument, for NaN or inf in ``u_hat`` or ``A``, NaN or −inf in
        ``b``, NaN in ``lo``/``hi``, ``lo > hi``, or shapes that do not fit. Value checks run on concrete
        inputs; under ``jit`` only the shape checks run (a traced value cannot be inspected), and a
        problem with such a value returns ``u``, ``correction`` and ``violation`` NaN and
        ``feasible`` False.

    Works in the input dtype (enable ``jax_enable_x64`` for float64) and inside ``jit``/``vmap``,
    and is differentiable (``jax.grad``, ``jax.jvp``) in every argument: the derivative of the
    KKT system at the solution's active set (one of the one-sided derivatives where that set is
    degenerate; a zero tangent where the set is empty).
    A single problem given as numpy arrays (the path of a Gymnasium wrapper) is solved on the host
    in one call to the C++ kernel (DAQP where the kernel is not built), exact too, and its record
    holds numpy arrays; so is a float64 numpy batch where the kernel is built and JAX has float64
    (the jitted path's points, without copying the inputs into JAX's buffers).
    """
    if solver not in ("auto", "jax"):
        raise ValueError(f"solver must be 'auto' or 'jax', got {solver!r}")
    # (numpy arrays tested first: isinstance against jax.Array is the slower test, and this is
    # the path of one problem at a time, where the call's overhead is the whole cost)
    nd = np.ndarray
    on_host = type(u_hat) is nd and type(A) is nd and type(b) is nd
    on_host = on_host and (lo is None or type(lo) in _HOST_BOUND) and (hi is None or type(hi) in _HOST_BOUND)
    if on_host or not any(isinstance(x, jax.Array) for x in (u_hat, A, b, lo, hi)):
        out = _project_one_host(u_hat, A, b, lo, hi)
        if out is not None:
            return out
    given = (u_hat, A, b)
    u_hat, A, b, lo, hi = _check_inputs(u_hat, A, b, lo, hi)
    # arrays already on a device go on as they are (the checks read numpy views of them; passing
    # those views on would copy them to the device again)
    u_hat, A, b = (x if isinstance(x, jax.Array) else y for x, y in zip(given, (u_hat, A, b), strict=True))
    boxed = not (_all_equal(lo, -np.inf) and _all_equal(hi, np.inf))
    if solver == "auto" and not any(isinstance(x, jax.Array) for x in (*given, lo, hi)):
        out = _project_batch_host(u_hat, A, b, lo, hi, boxed)
        if out is not None:
            return out
    return _project(u_hat, A, b, lo, hi, boxed=boxed, native=solver == "auto")


_HOST_BOUND = (np.ndarray, float, int)


@partial(jax.jit, static_argnames=("boxed", "native"))
def _project(u_hat, A, b, lo, hi, *, boxed: bool, native: bool = True) -> Projection:
    """Broadcast the batch dimensions, solve the flat batch, restore the shapes (one jitted call,
    so a call pays one dispatch, not one per array operation)."""
    batch = jnp.broadcast_shapes(u_hat.shape[:-1], A.shape[:-2], b.shape[:-1], lo.shape[:-1], hi.shape[:-1])
    d, m = u_hat.shape[-1], A.shape[-2]
    flat = int(np.prod(batch, dtype=np.int64))
    dtype = jnp.result_type(u_hat, A, b, lo, hi)
    dtype = dtype if jnp.issubdtype(dtype, jnp.floating) else jnp.result_type(float)

    def spread(x, tail):
        return jnp.broadcast_to(x.astype(dtype), (*batch, *tail)).reshape(flat, *tail)

    u_hat, A, b, lo, hi = spread(u_hat, (d,)), spread(A, (m, d)), spread(b, (m,)), spread(lo, (d,)), spread(hi, (d,))
    out = _project_differentiable(u_hat, A, b, lo, hi, boxed, native)
    # what _check_inputs refuses, where a traced input could not be inspected: such a problem
    # says so (u NaN, not feasible) instead of returning a point (it never is one on concrete input)
    bad = jnp.any(~jnp.isfinite(u_hat), axis=-1) | jnp.any(~jnp.isfinite(A), axis=(-2, -1))
    bad = bad | jnp.any(jnp.isnan(b) | (b == -jnp.inf), axis=-1)
    bad = bad | jnp.any(jnp.isnan(lo) | jnp.isnan(hi) | (lo > hi), axis=-1)
    nan = jnp.asarray(jnp.nan, dtype)
    return Projection(
        u=jnp.where(bad[:, None], nan, out.u).reshape(*batch, d),
        correction=jnp.where(bad, nan, out.correction).reshape(batch),
        violation=jnp.where(bad, nan, out.violation).reshape(batch),
        feasible=(out.feasible & ~bad).reshape(batch),
        active=(out.active & ~bad[:, None]).reshape(*batch, m),
    )


@partial(jax.custom_jvp, nondiff_argnums=(5, 6))
def _project_differentiable(u_hat, A, b, lo, hi, boxed, native) -> Projection:
    """:func:`_project_flat` with its derivative from the KKT system at the solution's active set
    (the solvers' loops and the FFI call have none of their own; see :func:`_project_jvp`)."""
    return _project_flat(u_hat, A, b, lo, hi, boxed, native)


@_project_differentiable.defjvp
def _project_jvp(boxed, native, primals, tangents):
    """The derivative of ``u*(û, A, b, lo, hi)`` on a flat batch, from the KKT system.

    At a solution whose active set is locally fixed, u* is the projection onto an affine set: the
    coordinates C at a bound (u_C = lo_C or hi_C) and, on the free ones F, the active rows S,
    ``G u_F = b_S − A_{S,C} u_C`` with ``G = A_{S,F}``. Stationarity ``û_F − u_F = Gᵀλ`` and
    ``G u_F = h`` differentiated give, with G⁺ the pseudo-inverse and ``P = I − G⁺G``,

        du_C = dlo_C or dhi_C,
        du_F = P (dû_F − dGᵀλ) + G⁺ (db_S − dA_S u − A_{S,C} du_C),   λ = G⁺ᵀ (û_F − u_F),

    the derivative wherever the active set is strictly complementary with independent active
    rows. Elsewhere u* is not differentiable, and this is one of its one-sided derivatives: a
    constraint that holds with equality counts as active whatever its multiplier, and dependent
    active rows take G⁺'s least-norm multipliers. Where the set is empty the least-violation
    point's tangent is zero (it is not differentiated). ``correction`` and ``violation`` get the
    tangents of their formulas at u*.
    """
    u_hat, A, b, lo, hi = primals
    du_hat, dA, db, dlo, dhi = tangents
    out = _project_flat(u_hat, A, b, lo, hi, boxed, native)
    u, feasible = out.u, out.feasible
    tol = _tolerance(jnp.concatenate([u, lo, hi], axis=1).T)[:, None]  # (B, 1)
    at_lo = jnp.isfinite(lo) & (u <= lo + tol * (1 + jnp.abs(lo)))
    at_hi = ~at_lo & jnp.isfinite(hi) & (u >= hi - tol * (1 + jnp.abs(hi)))
    free = ~(at_lo | at_hi)
    du_fixed = jnp.where(at_lo, dlo, jnp.where(at_hi, dhi, 0))
    if A.shape[1]:
        active = out.active  # (B, m): the rows that hold with equality at u
        G = jnp.where(active[:, :, None] & free[:, None, :], A, 0)  # (B, m, d)
        dG = jnp.where(active[:, :, None] & free[:, None, :], dA, 0)
        G_pinv = jnp.linalg.pinv(G)  # (B, d, m)
        lam = jnp.einsum("bdm,bd->bm", G_pinv, jnp.where(free, u_hat - u, 0))
        w = jnp.where(free, du_hat - jnp.einsum("bmd,bm->bd", dG, lam), 0)
        q = db - jnp.einsum("bmd,bd->bm", dA, u) - jnp.einsum("bmd,bd->bm", A, du_fixed)
        q = jnp.where(active, q, 0)
        pw = w - jnp.einsum("bdm,bmk,bk->bd", G_pinv, G, w)
        du_free = pw + jnp.einsum("bdm,bm->bd", G_pinv, q)
        residual = jnp.einsum("bmd,bd->bm", A, u) - b
        d_residual = jnp.einsum("bmd,bd->bm", dA, u) - db
    else:
        du_free = du_hat
    du = jnp.where(free, du_free, du_fixed)
    du = jnp.where(feasible[:, None], du, 0)
    diff = u - u_hat
    correction = out.correction
    d_correction = jnp.sum(diff * (du - du_hat), axis=1) / jnp.where(correction > 0, correction, 1)
    d_correction = jnp.where(correction > 0, d_correction, 0)
    if A.shape[1]:
        # the violation max_j (A u − b)_j⁺ moves with its worst row (0 on a feasible problem)
        d_residual = d_residual + jnp.einsum("bmd,bd->bm", A, du)
        worst = jnp.argmax(residual, axis=1)
        d_violation = jnp.take_along_axis(d_residual, worst[:, None], axis=1)[:, 0]
        d_violation = jnp.where(feasible | (out.violation <= 0), 0, d_violation)
    else:
        d_violation = jnp.zeros_like(correction)
    zero = lambda x: np.zeros(x.shape, jax.dtypes.float0)  # noqa: E731  (bool outputs)
    return out, Projection(du, d_correction, d_violation, zero(out.feasible), zero(out.active))


# DAQP reads bounds beyond this magnitude as absent.
_DAQP_INF = 1e30
_DAQP_SETTINGS = {"primal_tol": 1e-12}
_EYE: dict[int, np.ndarray] = {}
_EPS64 = float(np.finfo(np.float64).eps)


def _project_one_host(u_hat, A, b, lo, hi, margin: float = 0.0) -> Projection | None:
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


def host_filter(u_hat, A, b, lo, hi, margin: float, f32: bool) -> tuple[np.ndarray, list[float]] | None:
    """The safety filter's call at every step: ``(u, record)`` of :func:`_project_one_host` with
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


def _project_batch_host(u_hat, A, b, lo, hi, boxed: bool) -> Projection | None:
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
    if d < 2 or m < 2 or d > _NATIVE_MAX_DIM:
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
        sub = _project(*(jnp.asarray(x[empty]) for x in (u0, A0, b0, lo0, hi0)), boxed=boxed)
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
    if A0.shape != (m, d) or not 1 <= d <= _NATIVE_MAX_DIM:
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
    """:func:`_project_one_host` by DAQP (an exact dual active-set method in C), where the kernel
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


def project_halfspace(u_hat: ArrayLike, a: ArrayLike, b: ArrayLike) -> Array:
    """``argmin_u ‖u − û‖² s.t. a·u ≤ b`` in closed form: ``û − max(0, a·û − b)/‖a‖² · a``.

    Shapes: ``u_hat, a: (..., d)``, ``b: (...)``. A zero ``a`` leaves û unchanged.
    """
    u_hat, a = jnp.asarray(u_hat), jnp.asarray(a)
    excess = jnp.sum(a * u_hat, axis=-1) - b
    aa = jnp.sum(a * a, axis=-1)
    scale = jnp.where(aa > 0, jnp.maximum(excess, 0) / jnp.where(aa > 0, aa, 1), 0)
    return u_hat - scale[..., None] * a


def project_box(u_hat: ArrayLike, lo: ArrayLike, hi: ArrayLike) -> Array:
    """``argmin_u ‖u − û‖² s.t. lo ≤ u ≤ hi``: the clip, coordinate by coordinate."""
    return jnp.clip(jnp.asarray(u_hat), jnp.asarray(lo), jnp.asarray(hi))


def safe_mask(violation: ArrayLike, tol: float = 0.0) -> Array:
    """Safe set of a discrete action space: ``violation ≤ tol`` per action, (..., n) bool.

    ``violation`` is any measure of how far each action breaks the constraint (0 or less when it
    does not), e.g. ``(1 − γ) h(x) − h(x'(a))`` for the one-step discrete-time CBF condition.
    """
    return jnp.asarray(violation) <= tol


def safe_argmax(q: ArrayLike, safe: ArrayLike, violation: ArrayLike | None = None) -> DiscreteProjection:
    """Projected greedy action ``a⊥ = argmax_{a ∈ A_s} q(a)`` (§4.1, Theorem 1).

    Args:
      q: (..., n) action values.
      safe: (..., n) bool safe mask (see :func:`safe_mask`).
      violation: optional (..., n): when no action is safe, the action with the least violation
        is returned (ties broken by q); without it, the unconstrained argmax.

    Returns: a :class:`DiscreteProjection`; ``feasible`` is False where the safe set was empty.
    """
    q = jnp.asarray(q)
    safe = jnp.asarray(safe, dtype=bool)
    if q.shape != safe.shape:
        raise ValueError(f"q {q.shape} and safe {safe.shape} must have the same shape")
    if q.ndim == 0 or q.shape[-1] == 0:
        raise ValueError(f"q must have a non-empty last (action) axis, got shape {q.shape}")
    neg = jnp.asarray(-jnp.inf, q.dtype)
    greedy = jnp.argmax(q, axis=-1)
    a_safe = jnp.argmax(jnp.where(safe, q, neg), axis=-1)
    feasible = jnp.any(safe, axis=-1)
    if violation is None:
        fallback = greedy
    else:
        violation = jnp.asarray(violation)
        if violation.shape != q.shape:
            raise ValueError(f"violation {violation.shape} must have the shape of q {q.shape}")
        least = violation <= jnp.min(violation, axis=-1, keepdims=True)
        fallback = jnp.argmax(jnp.where(least, q, neg), axis=-1)
    action = jnp.where(feasible, a_safe, fallback)
    return DiscreteProjection(action=action, feasible=feasible, corrected=action != greedy)


# ----------------------------------------------------------------------------------------------
# validation


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_inputs(u_hat, A, b, lo, hi):
    """Shapes always; values where they are concrete. numpy for concrete inputs: a JAX operation
    outside ``jit`` costs tens of µs, which would dominate a single small problem."""
    concrete = all(_is_concrete(x) for x in (u_hat, A, b, lo, hi))
    xp = np if concrete else jnp

    def arr(x, name):
        try:
            x = xp.asarray(x)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{name} must be an array of numbers: {err}") from None
        if not (xp.issubdtype(x.dtype, xp.floating) or xp.issubdtype(x.dtype, xp.integer) or x.dtype == bool):
            raise ValueError(f"{name} must be an array of numbers, got dtype {x.dtype}")
        return x

    u_hat, A, b = arr(u_hat, "u_hat"), arr(A, "A"), arr(b, "b")
    if u_hat.ndim < 1:
        raise ValueError(f"u_hat must have shape (..., d), got {u_hat.shape}")
    d = u_hat.shape[-1]
    if d == 0:
        raise ValueError("u_hat must have at least one action dimension (d ≥ 1)")
    if A.ndim < 2 or A.shape[-1] != d:
        raise ValueError(f"A must have shape (..., m, {d}) to match u_hat {u_hat.shape}, got {A.shape}")
    m = A.shape[-2]
    if b.ndim < 1 or b.shape[-1] != m:
        raise ValueError(f"b must have shape (..., {m}) to match A {A.shape}, got {b.shape}")
    dtype = xp.result_type(u_hat, A, b, xp.float32)
    bounds = []
    for x, name, default in ((lo, "lo", -np.inf), (hi, "hi", np.inf)):
        x = xp.full((d,), default, dtype) if x is None else arr(x, name).astype(dtype, copy=False)
        if x.ndim == 0:
            x = xp.broadcast_to(x, (d,))
        if x.shape[-1] != d:
            raise ValueError(f"{name} must be a scalar or have shape (..., {d}), got {x.shape}")
        bounds.append(x)
    lo, hi = bounds
    try:
        np.broadcast_shapes(u_hat.shape[:-1], A.shape[:-2], b.shape[:-1], lo.shape[:-1], hi.shape[:-1])
    except ValueError:
        raise ValueError(
            "batch dimensions do not broadcast: "
            f"u_hat {u_hat.shape}, A {A.shape}, b {b.shape}, lo {lo.shape}, hi {hi.shape}"
        ) from None
    if concrete:
        for x, name in ((u_hat, "u_hat"), (A, "A")):
            if not (_finite_sum(x) or np.isfinite(x).all()):
                raise ValueError(f"{name} contains NaN or inf")
        if not (np.isfinite(b.sum()) or (b > -np.inf).all()):  # (NaN fails the comparison)
            raise ValueError("b contains NaN or -inf (b = +inf is allowed: a row left out)")
        # one pass for a valid box (NaN fails lo ≤ hi); the entry-wise checks name what is wrong
        if not ((lo <= hi).all() and not (lo == np.inf).any() and not (hi == -np.inf).any()):
            for x, name in ((lo, "lo"), (hi, "hi")):
                if np.isnan(x).any():
                    raise ValueError(f"{name} contains NaN")
            if (lo > hi).any():
                raise ValueError("lo > hi in at least one coordinate: the action box is empty")
            raise ValueError("lo must be < +inf and hi > -inf (use ±inf only for a missing bound)")
    return u_hat, A, b, lo, hi


def _finite_sum(x: np.ndarray) -> bool:
    """True when a sum over x is finite, which proves every entry finite (False may also mean an
    overflowing sum: the caller then checks entry by entry). A contiguous float array's ``x·x``
    (BLAS) costs about a third of ``x.sum()``, and a fifth of ``isfinite`` on the (8, 20) batch."""
    if x.dtype.kind != "f":
        return True  # integers and booleans are finite
    if x.flags.c_contiguous and x.size:
        flat = x.reshape(-1)
        return bool(np.isfinite(np.dot(flat, flat)))
    return bool(np.isfinite(x.sum()))


# ----------------------------------------------------------------------------------------------
# dispatch over shapes (all static)


def _project_flat(u_hat, A, b, lo, hi, boxed: bool, native: bool) -> Projection:
    """``(B, d), (B, m, d), (B, m), (B, d), (B, d)`` → Projection with batch B.

    ``boxed=False`` (static) promises that lo = −inf and hi = +inf, so the box rows are left out.
    """
    n = u_hat.shape[0]
    if n > CHUNK:
        pad = -n % CHUNK

        def padded(x):
            x = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad, *x.shape[1:]))]) if pad else x
            return x.reshape(-1, CHUNK, *x.shape[1:])

        def chunk(args):
            u_c, A_c, b_c, lo_c, hi_c = args
            return _project_chunk(u_c, A_c, b_c, lo_c, hi_c, boxed, native)

        parts = lax.map(chunk, tuple(map(padded, (u_hat, A, b, lo, hi))))
        return jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:])[:n], parts)
    return _project_chunk(u_hat, A, b, lo, hi, boxed, native)


def _project_chunk(u_hat, A, b, lo, hi, boxed, native) -> Projection:
    m = A.shape[1]
    d = u_hat.shape[1]
    if m == 0:
        return _record(u_hat, jnp.clip(u_hat, lo, hi), A, b, jnp.ones(u_hat.shape[0], bool))
    if d == 1:
        u, feasible = _interval(u_hat, A, b, lo, hi)
    elif m == 1 and not boxed:
        u = project_halfspace(u_hat, A[:, 0], b[:, 0])
        feasible = jnp.any(A[:, 0] != 0, axis=-1) | (b[:, 0] >= 0)
    elif m == 1:
        u, feasible = _halfspace_box(u_hat, A[:, 0], b[:, 0], lo, hi)
        return _record(u_hat, u, A, b, feasible)  # the least-violation point included
    else:
        u, feasible = _active_set(u_hat, A, b, lo, hi, boxed, native)
    u = lax.cond(
        jnp.all(feasible),
        lambda: u,
        lambda: jnp.where(feasible[:, None], u, _least_violation(u_hat, A, b, lo, hi, boxed, native)),
    )
    return _record(u_hat, u, A, b, feasible)


def _all_equal(x, value) -> bool:
    """True when x is concrete and every entry equals value (a static fact for dispatch)."""
    return _is_concrete(x) and bool(np.all(np.asarray(x) == value))


def _record(u_hat, u, A, b, feasible) -> Projection:
    """The result record of ``u``, batch-first, with the sums and maxima over the short axes
    unrolled over slices (a reduce over the minor axis, or a transpose to batch-last, cost 3-6x as
    much on CPU)."""
    m = A.shape[1]
    columns = lambda x: [x[..., i] for i in range(x.shape[-1])]  # noqa: E731
    if m:
        residual = reduce(jnp.add, [a * u[:, i, None] for i, a in enumerate(columns(A))]) - b  # (B, m)
        norms = jnp.sqrt(reduce(jnp.add, [a * a for a in columns(A)]))
        worst = jnp.maximum(reduce(jnp.maximum, columns(residual)), 0)
    else:
        residual = norms = b
        worst = jnp.zeros(u.shape[:1], u.dtype)
    tol = _tolerance(u.T)
    return Projection(
        u=u,
        correction=jnp.sqrt(reduce(jnp.add, [x * x for x in columns(u - u_hat)])),
        violation=worst,
        feasible=feasible,
        active=jnp.abs(residual) <= 10 * tol[:, None] * (1 + norms),
    )


def _tolerance(u):
    """Per-problem absolute tolerance on (unit-row) violations, ``u: (k, B) → (B,)``: 1000 ulps of
    the magnitude of the points involved (infinite entries ignored), above the drift of the
    iterate over many rank-1 updates (2e-13 × scale in float64). Not of the right-hand sides: a
    far, irrelevant row with a large b would otherwise loosen every decision (in float32, a
    tolerance of 0.1 at |b| = 800)."""
    eps = jnp.finfo(u.dtype).eps
    return 1e3 * eps * (1 + reduce(jnp.maximum, [jnp.where(jnp.isfinite(x), jnp.abs(x), 0) for x in u]))


# ----------------------------------------------------------------------------------------------
# one action dimension: an interval


def _interval(u_hat, A, b, lo, hi):
    """d = 1: each row a·u ≤ b is u ≤ b/a (a > 0), u ≥ b/a (a < 0) or 0 ≤ b (a = 0)."""
    a, u0 = A[:, :, 0], u_hat[:, 0]
    pos, neg = a > 0, a < 0
    ratio = b / jnp.where(a != 0, a, 1)
    upper = jnp.minimum(hi[:, 0], jnp.min(jnp.where(pos, ratio, jnp.inf), axis=1))
    lower = jnp.maximum(lo[:, 0], jnp.max(jnp.where(neg, ratio, -jnp.inf), axis=1))
    tol = _tolerance(jnp.stack([u0, lower, upper]))
    ok_zero = jnp.all(pos | neg | (b >= -tol[:, None]), axis=1)
    feasible = (lower <= upper + tol) & ok_zero
    u = jnp.clip(u0, lower, jnp.maximum(lower, upper))
    return u[:, None], feasible


# ----------------------------------------------------------------------------------------------
# one row and the box: the multiplier on its segment


def _halfspace_box(u_hat, a, b, lo, hi):
    """``argmin ‖u − û‖² s.t. a·u ≤ b, lo ≤ u ≤ hi`` for ``û, a, lo, hi: (B, d)``, ``b: (B,)``.

    With the unit row (â, b̂) the solution is ``u(λ) = clip(û − λ â, lo, hi)`` for the multiplier
    λ ≥ 0 that makes ``g(λ) = â·u(λ) − b̂`` zero (λ = 0 when g(0) ≤ 0). g is continuous,
    non-increasing, and linear between the breakpoints ``(û_i − hi_i)/â_i``, ``(û_i − lo_i)/â_i``
    where a coordinate meets a bound. So the root lies between the largest breakpoint with g > 0
    and the smallest with g ≤ 0 (adjacent, by monotonicity); on that segment the coordinates at a
    bound stay there and the free set F is fixed, which gives λ exactly:
    ``λ = (â_F·û_F + â_C·u_C − b̂) / ‖â_F‖²``. Beyond the last finite breakpoint g keeps falling
    only if some coordinate can move without bound; if it cannot and g stays above zero, the box
    misses the halfspace, and the least-violation point is the box's minimiser of â·u, the
    vertex in the coordinates â involves and clip(û) in the others (nearest û among minimisers).
    """
    norm = jnp.sqrt(jnp.sum(a * a, axis=1))
    zero = norm == 0
    a = a / jnp.where(zero, 1, norm)[:, None]
    b = b / jnp.where(zero, 1, norm)
    tol = _tolerance(jnp.concatenate([u_hat, lo, hi], axis=1).T)

    def g(lam):  # lam: (B, K) → (B, K)
        u = jnp.clip(u_hat[:, None] - lam[..., None] * a[:, None], lo[:, None], hi[:, None])
        return jnp.sum(a[:, None] * u, axis=-1) - b[:, None]

    nonzero = a != 0
    safe = jnp.where(nonzero, a, 1)
    t = jnp.concatenate([(u_hat - hi) / safe, (u_hat - lo) / safe], axis=1)  # (B, 2d)
    valid = jnp.concatenate([nonzero, nonzero], axis=1) & jnp.isfinite(t) & (t > 0)
    t = jnp.where(valid, t, 0)
    g_t = g(t)
    t_lo = jnp.max(jnp.where(valid & (g_t > 0), t, 0), axis=1)
    below = valid & (g_t <= 0)
    t_hi = jnp.min(jnp.where(below, t, jnp.inf), axis=1)
    # a coordinate with no bound in the direction −â moves forever: g → −∞
    unbounded = jnp.any((a > 0) & jnp.isneginf(lo) | (a < 0) & jnp.isposinf(hi), axis=1)
    mid = jnp.where(jnp.isfinite(t_hi), 0.5 * (t_lo + t_hi), t_lo + 1)
    v = u_hat - mid[:, None] * a
    free = nonzero & (v > lo) & (v < hi)
    fixed = jnp.where(free, u_hat, jnp.clip(v, lo, hi))
    slope = jnp.maximum(jnp.sum(jnp.where(free, a * a, 0), axis=1), jnp.finfo(a.dtype).tiny)  # ‖â_F‖²
    lam = (jnp.sum(a * fixed, axis=1) - b) / slope
    u_root = jnp.clip(u_hat - lam[:, None] * a, lo, hi)
    vertex = jnp.where(a > 0, lo, jnp.where(a < 0, hi, jnp.clip(u_hat, lo, hi)))
    g_min = jnp.sum(jnp.where(nonzero, a * vertex, 0), axis=1) - b
    inside = g(jnp.zeros_like(b)[:, None])[:, 0] <= tol
    root = ~inside & (jnp.any(below, axis=1) | unbounded)
    u = jnp.where(inside[:, None], jnp.clip(u_hat, lo, hi), jnp.where(root[:, None], u_root, vertex))
    feasible = inside | root | (g_min <= tol)
    # a zero row: 0 ≤ b holds or not, and u is the box point nearest û either way
    u = jnp.where(zero[:, None], jnp.clip(u_hat, lo, hi), u)
    return u, jnp.where(zero, b >= -tol, feasible)


# ----------------------------------------------------------------------------------------------
# the general case: a batched dual active-set method


def _active_set(u_hat, A, b, lo, hi, boxed, native):
    """The dual active-set solve of the batch → (u, feasible)."""
    u, infeasible = solve(A, b, u_hat, lo, hi, _tolerance(u_hat.T), boxed, native)
    return u, ~infeasible


# ----------------------------------------------------------------------------------------------
# infeasible sets: the least-violation point


def _least_violation(u_hat, A, b, lo, hi, boxed, native):
    """The box point minimising max_j (â_j·u − b̂_j) (unit rows), nearest û among those.

    Solved as ``min ‖u − û‖² + (t + K)²  s.t.  â_j·u − t ≤ b̂_j, box`` in d + 1 dimensions: for K
    beyond the largest multiplier the optimum has t = t* exactly (an exact penalty), and u is then
    the projection of û onto the box ∩ {â u ≤ b̂ + t*}. Rows with a zero normal cannot be changed
    by u and are left out.
    """
    n, m, d = A.shape
    norms = jnp.sqrt(jnp.sum(A * A, axis=2))
    zero = norms == 0
    An = A / jnp.where(zero, 1, norms)[..., None]
    bn = jnp.where(zero, jnp.inf, b / jnp.where(zero, 1, norms))  # zero rows: out
    finite_box = jnp.where(jnp.isfinite(lo), jnp.abs(lo), 0) + jnp.where(jnp.isfinite(hi), jnp.abs(hi), 0)
    scale = (
        1
        + jnp.max(jnp.abs(u_hat), axis=1)
        + jnp.max(jnp.where(zero, 0, jnp.abs(bn)), axis=1, initial=0.0)
        + jnp.max(finite_box, axis=1)
    )
    lift = jnp.concatenate([An, -jnp.ones((n, m, 1), A.dtype)], axis=2)
    u1 = jnp.concatenate([u_hat, -_INFEASIBLE_PENALTY * scale[:, None]], axis=1)
    inf = jnp.full((n, 1), jnp.inf, A.dtype)
    lo1, hi1 = jnp.concatenate([lo, -inf], axis=1), jnp.concatenate([hi, inf], axis=1)
    tol = 1e3 * jnp.finfo(A.dtype).eps * scale * _INFEASIBLE_PENALTY
    # no compaction here: this rarely-taken path is not worth its extra compile time
    u, _ = solve(lift, bn, u1, lo1, hi1, tol, boxed, native, compact=False)
    return jnp.clip(u[:, :d], lo, hi)
