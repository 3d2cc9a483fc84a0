"""The projection's math: the jitted solve of a flat batch of problems (6), (43), its closed
forms, its dispatch over shapes, its result record and its derivative (the method is described in
:mod:`cbfrl.projection`, the API above it; the host's fast paths are :mod:`cbfrl.host_projection`).

Every function here takes one :class:`Problem`, batch-first, in the order ``(u_hat, A, b, lo, hi)``.
"""

from __future__ import annotations

from functools import partial, reduce
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from cbfrl._active_set import solve

HostOrDevice = jax.Array | np.ndarray
"""What a result holds: JAX arrays, or numpy arrays where the problem was solved on the host."""

# Problems per chunk of a large batch: a batch that outgrows the cache costs more per problem
# (docs/measurements.md), and each chunk gets its own early exit.
CHUNK = 4096
# The exact penalty of the infeasible fallback, relative to the problem's scale.
_INFEASIBLE_PENALTY = 1e6


class Problem(NamedTuple):
    """A batch of problems ``argmin_u ‖u − û‖² s.t. A u ≤ b, lo ≤ u ≤ hi``, batch-first:
    ``u_hat: (..., d)``, ``A: (..., m, d)``, ``b: (..., m)``, ``lo, hi: (..., d)`` into
    :func:`project_jit` (broadcast there), and flat, ``(B, d)``, ``(B, m, d)``, … below it."""

    u_hat: jax.typing.ArrayLike
    A: jax.typing.ArrayLike
    b: jax.typing.ArrayLike
    lo: jax.typing.ArrayLike
    hi: jax.typing.ArrayLike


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


@partial(jax.jit, static_argnames=("boxed", "native"))
def project_jit(p: Problem, *, boxed: bool, native: bool = True) -> Projection:
    """Broadcast the batch dimensions of ``p`` (checked shapes, not yet flat), solve the flat batch,
    restore the shapes (one jitted call, so a call pays one dispatch, not one per array operation).
    ``boxed=False`` promises that lo = −inf and hi = +inf; ``native`` lets the C++ kernel solve."""
    u_hat, A, b, lo, hi = p
    batch = jnp.broadcast_shapes(u_hat.shape[:-1], A.shape[:-2], b.shape[:-1], lo.shape[:-1], hi.shape[:-1])
    d, m = u_hat.shape[-1], A.shape[-2]
    flat = int(np.prod(batch, dtype=np.int64))
    dtype = jnp.result_type(u_hat, A, b, lo, hi)
    dtype = dtype if jnp.issubdtype(dtype, jnp.floating) else jnp.result_type(float)

    def spread(x, tail):
        return jnp.broadcast_to(x.astype(dtype), (*batch, *tail)).reshape(flat, *tail)

    u_hat, A, b, lo, hi = spread(u_hat, (d,)), spread(A, (m, d)), spread(b, (m,)), spread(lo, (d,)), spread(hi, (d,))
    out = _project_differentiable(Problem(u_hat, A, b, lo, hi), boxed, native)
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


@partial(jax.custom_jvp, nondiff_argnums=(1, 2))
def _project_differentiable(p: Problem, boxed: bool, native: bool) -> Projection:
    """:func:`_project_flat` with its derivative from the KKT system at the solution's active set
    (the solvers' loops and the FFI call have none of their own; see :func:`_project_jvp`)."""
    return _project_flat(p, boxed, native)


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
    (p,), (dp,) = primals, tangents
    u_hat, A, b, lo, hi = p
    du_hat, dA, db, dlo, dhi = dp
    out = _project_flat(p, boxed, native)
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


def project_halfspace(u_hat: jax.typing.ArrayLike, a: jax.typing.ArrayLike, b: jax.typing.ArrayLike) -> jax.Array:
    """``argmin_u ‖u − û‖² s.t. a·u ≤ b`` in closed form: ``û − max(0, a·û − b)/‖a‖² · a``.

    Shapes: ``u_hat, a: (..., d)``, ``b: (...)``. A zero ``a`` leaves û unchanged.
    """
    u_hat, a = jnp.asarray(u_hat), jnp.asarray(a)
    excess = jnp.sum(a * u_hat, axis=-1) - b
    aa = jnp.sum(a * a, axis=-1)
    scale = jnp.where(aa > 0, jnp.maximum(excess, 0) / jnp.where(aa > 0, aa, 1), 0)
    return u_hat - scale[..., None] * a


# ----------------------------------------------------------------------------------------------
# dispatch over shapes (all static)


def _project_flat(p: Problem, boxed: bool, native: bool) -> Projection:
    """A flat :class:`Problem` of batch B → its Projection, in chunks of :data:`CHUNK`.

    ``boxed=False`` (static) promises that lo = −inf and hi = +inf, so the box rows are left out.
    """
    n = p.u_hat.shape[0]
    if n > CHUNK:
        pad = -n % CHUNK

        def padded(x):
            x = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad, *x.shape[1:]))]) if pad else x
            return x.reshape(-1, CHUNK, *x.shape[1:])

        def chunk(q: Problem) -> Projection:
            return _project_chunk(q, boxed, native)

        parts = lax.map(chunk, Problem(*map(padded, p)))
        return jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:])[:n], parts)
    return _project_chunk(p, boxed, native)


def _project_chunk(p: Problem, boxed: bool, native: bool) -> Projection:
    m = p.A.shape[1]
    d = p.u_hat.shape[1]
    if m == 0:
        return _record(p, jnp.clip(p.u_hat, p.lo, p.hi), jnp.ones(p.u_hat.shape[0], bool))
    if d == 1:
        u, feasible = _interval(p)
    elif m == 1 and not boxed:
        u = project_halfspace(p.u_hat, p.A[:, 0], p.b[:, 0])
        feasible = jnp.any(p.A[:, 0] != 0, axis=-1) | (p.b[:, 0] >= 0)
    elif m == 1:
        u, feasible = _halfspace_box(p)
        return _record(p, u, feasible)  # the least-violation point included
    else:
        u, feasible = _active_set(p, boxed, native)
    u = lax.cond(
        jnp.all(feasible),
        lambda: u,
        lambda: jnp.where(feasible[:, None], u, _least_violation(p, boxed, native)),
    )
    return _record(p, u, feasible)


def _record(p: Problem, u, feasible) -> Projection:
    """The result record of ``u`` for ``p``, batch-first, with the sums and maxima over the short axes
    unrolled over slices (a reduce over the minor axis, or a transpose to batch-last, cost 3-6x as
    much on CPU)."""
    u_hat, A, b = p.u_hat, p.A, p.b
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


def _interval(p: Problem):
    """d = 1: each row a·u ≤ b is u ≤ b/a (a > 0), u ≥ b/a (a < 0) or 0 ≤ b (a = 0)."""
    u_hat, A, b, lo, hi = p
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


def _halfspace_box(p: Problem):
    """``argmin ‖u − û‖² s.t. a·u ≤ b, lo ≤ u ≤ hi`` for the one row ``a = A[:, 0]: (B, d)``,
    ``b = b[:, 0]: (B,)``.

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
    u_hat, lo, hi = p.u_hat, p.lo, p.hi
    a, b = p.A[:, 0], p.b[:, 0]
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


def _active_set(p: Problem, boxed: bool, native: bool):
    """The dual active-set solve of the batch → (u, feasible)."""
    u, infeasible = solve(*p, _tolerance(p.u_hat.T), boxed, native)
    return u, ~infeasible


# ----------------------------------------------------------------------------------------------
# infeasible sets: the least-violation point


def _least_violation(p: Problem, boxed: bool, native: bool):
    """The box point minimising max_j (â_j·u − b̂_j) (unit rows), nearest û among those.

    Solved as ``min ‖u − û‖² + (t + K)²  s.t.  â_j·u − t ≤ b̂_j, box`` in d + 1 dimensions: for K
    beyond the largest multiplier the optimum has t = t* exactly (an exact penalty), and u is then
    the projection of û onto the box ∩ {â u ≤ b̂ + t*}. Rows with a zero normal cannot be changed
    by u and are left out.
    """
    u_hat, A, b, lo, hi = p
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
    u, _ = solve(u1, lift, bn, lo1, hi1, tol, boxed, native, compact=False)
    return jnp.clip(u[:, :d], lo, hi)
