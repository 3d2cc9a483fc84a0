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

from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from cbfrl import host_projection
from cbfrl._qp import CHUNK, DiscreteProjection, HostOrDevice, Problem, Projection, project_halfspace, project_jit

__all__ = [
    "CHUNK",
    "DiscreteProjection",
    "HostOrDevice",
    "Projection",
    "project",
    "project_box",
    "project_halfspace",
    "safe_argmax",
    "safe_mask",
]

Array = jax.Array
ArrayLike = jax.typing.ArrayLike
"""What the public functions take: JAX or numpy arrays, scalars, nested sequences of numbers."""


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
        out = host_projection.project_one(u_hat, A, b, lo, hi)
        if out is not None:
            return out
    given = (u_hat, A, b)
    u_hat, A, b, lo, hi = _check_inputs(u_hat, A, b, lo, hi)
    # arrays already on a device go on as they are (the checks read numpy views of them; passing
    # those views on would copy them to the device again)
    u_hat, A, b = (x if isinstance(x, jax.Array) else y for x, y in zip(given, (u_hat, A, b), strict=True))
    boxed = not (_all_equal(lo, -np.inf) and _all_equal(hi, np.inf))
    if solver == "auto" and not any(isinstance(x, jax.Array) for x in (*given, lo, hi)):
        out = host_projection.project_batch(u_hat, A, b, lo, hi, boxed)
        if out is not None:
            return out
    return project_jit(Problem(u_hat, A, b, lo, hi), boxed=boxed, native=solver == "auto")


_HOST_BOUND = (np.ndarray, float, int)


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


def _all_equal(x, value) -> bool:
    """True when x is concrete and every entry equals value (a static fact for dispatch)."""
    return _is_concrete(x) and bool(np.all(np.asarray(x) == value))
