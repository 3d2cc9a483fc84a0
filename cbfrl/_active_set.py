"""The batched dual active-set solver of :func:`cbfrl.project`'s general case (Goldfarb and Idnani
1983), batch-last for XLA on CPU, and its dispatch to the C++ kernel of the same method
(:mod:`cbfrl._native`). :func:`solve` is the entry point; the method, and why it is exact, are in
:mod:`cbfrl.projection`'s docstring.
"""

from __future__ import annotations

import math
from functools import partial, reduce
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from cbfrl import _native

Array = jax.Array


def _batch_last(A, b, u):
    """``(B, m, d), (B, m), (B, d) → (m, d, B), (m, B), (d, B)``: reductions over the short axes
    then run element-wise across the batch (reductions over a short minor axis are slow on CPU)."""
    return jnp.transpose(A, (1, 2, 0)), b.T, u.T


class _GIState(NamedTuple):
    """Solver state, batch-last (see :func:`_gi_solve`); d slots hold the active rows."""

    u: Array  # (d, B) primal iterate
    N: Array  # (d slots, d, B) normals of the active rows (zero in free slots)
    b_act: Array  # (d slots, B) right-hand sides of the active rows
    G: Array  # (d, d, B) inverse Gram matrix of the active rows (zero outside them), symmetric
    lam: Array  # (d slots, B) multipliers of the active rows
    used: Array  # (d slots, B) bool: the slot holds an active row
    p: Array  # (B,) int: row being added (-1: none pending)
    lam_p: Array  # (B,) multiplier accumulated for row p
    done: Array  # (B,) bool: converged or found infeasible
    infeasible: Array  # (B,) bool
    it: Array  # () iteration count


class Tolerances(NamedTuple):
    """The solver's rounding thresholds, in ulps of the working type (eps), for both solvers: the
    C++ kernel receives this table as attributes."""

    ulps: float = 1e3
    """The violation tolerance at an iterate u: this many ulps of its magnitude (at least the
    floor from û)."""
    blocking: float = 1e3
    """A multiplier direction r_k above this many ulps blocks the step (a drop candidate)."""
    noise: float = 1e4
    """A problem with no step left has converged if its worst violation is within this many
    tolerances (at most √eps of the scale in float32)."""


TOLERANCES = Tolerances()


# The C++ kernel's largest action dimension (cbfrl/_native/gi.cc, kMaxDim).
NATIVE_MAX_DIM = 16


def solve(u_hat, A, b, lo, hi, tol, boxed: bool, native: bool, compact: bool = True):
    """:func:`_gi_solve` on batch-first rows not yet normalised, ``u_hat, lo, hi: (B, d)``,
    ``A: (B, m, d)``, ``b: (B, m)``, ``tol: (B,)`` → ``(u, infeasible)`` (the kernel's own order of
    arguments is ``A, b, u_hat, lo, hi``).

    On CPU, where its compiler is found, the C++ kernel of the same method (:mod:`cbfrl._native`)
    solves the batch, one problem at a time in registers, on XLA's thread pool: the batched JAX
    form is memory-bound there (every step streams the whole batch's state; docs/measurements.md).
    Elsewhere, and as a fallback, the JAX solver. Both return the same points up to rounding
    (tested on both paths).
    """
    u0 = u_hat
    m, d = A.shape[1:]
    max_iter = 4 * ((m + 2 * d if boxed else m) + d) + 8

    def on_jax(A, b, u0, lo, hi, tol):
        At, bt, ut = _batch_last(A, b, u0)
        C, bn = _unit_rows(At, bt)
        u, infeasible, _ = _gi_solve(C, bn, ut, lo.T, hi.T, tol, boxed, max_iter, compact)
        return u.T, infeasible

    native = native and jnp.dtype(A.dtype).name in _native.TARGETS and d <= NATIVE_MAX_DIM
    if not (native and _native.available()):
        return on_jax(A, b, u0, lo, hi, tol)

    def on_cpu(A, b, u0, lo, hi, tol):
        target = _native.TARGETS[jnp.dtype(A.dtype).name][0]
        shapes = (jax.ShapeDtypeStruct(u0.shape, u0.dtype), jax.ShapeDtypeStruct(tol.shape, jnp.int32))
        call = jax.ffi.ffi_call(target, shapes, vmap_method="broadcast_all")
        factors = {name: np.float64(v) for name, v in TOLERANCES._asdict().items()}
        u, infeasible = call(A, b, u0, lo, hi, tol, boxed=boxed, max_iter=np.int64(max_iter), **factors)
        return u, infeasible != 0

    return lax.platform_dependent(A, b, u0, lo, hi, tol, cpu=on_cpu, default=on_jax)


def _unit_rows(A, b):
    """Rows scaled to unit normals, batch-last: ``(m, d, B), (m, B)``.

    Zero rows become the inert row 0·u ≤ +inf when 0 ≤ b, and stay as 0·u ≤ b < 0 (infeasible).
    """
    norms = jnp.sqrt(jnp.sum(A * A, axis=1))
    zero = norms == 0
    An = A / jnp.where(zero, 1, norms)[:, None]
    bn = jnp.where(zero, jnp.where(b >= 0, jnp.inf, b), b / jnp.where(zero, 1, norms))
    return An, bn


def _sum(x, axis: int):
    """Sum over a short axis as unrolled element-wise adds: XLA on CPU hands a ``reduce`` to a
    library kernel that was 3-6x slower here on these shapes."""
    return reduce(jnp.add, [lax.index_in_dim(x, i, axis, keepdims=False) for i in range(x.shape[axis])])


def _argmax0(x):
    """``(max, first argmax)`` over the leading axis, unrolled (see :func:`_sum`)."""
    best, arg = x[0], jnp.zeros(x.shape[1:], jnp.int32)
    for j in range(1, x.shape[0]):
        better = x[j] > best
        best, arg = jnp.where(better, x[j], best), jnp.where(better, j, arg)
    return best, arg


def _take0(x, index):
    """``x[index[b], ..., b]`` for every b: a gather along the leading axis, ``index: (B,)``."""
    return jnp.take_along_axis(x, index.reshape(1, *(1,) * (x.ndim - 2), -1), axis=0)[0]


def _stored(keep, fn, *args):
    """``fn(*args)`` with its results materialised: a ``lax.cond`` on a run-time predicate is a
    fusion boundary XLA cannot see through (``optimization_barrier`` is dropped on CPU). The
    stage is named after ``fn`` in the compiled program, for profiles."""

    name = (fn.func if isinstance(fn, partial) else fn).__name__.lstrip("_")

    def stage(*args):
        with jax.named_scope(f"stage_{name}"):
            return fn(*args)

    return lax.cond(keep, stage, stage, *args)


class _Step(NamedTuple):
    """What one iteration decided, for every problem of the batch."""

    p: Array  # (B,) the row being added
    n: Array  # (d, B) its normal
    b_p: Array  # (B,) its right-hand side
    r: Array  # (d slots, B) G⁻¹ N n
    z: Array  # (d, B) the step direction, n's part outside the active rows' span
    zz: Array  # (B,) ‖z‖²
    t: Array  # (B,) the step length
    move: Array  # (B,) bool: the problem takes a step
    add: Array  # (B,) bool: a full step (p joins the active set), else a partial one (a row drops)
    slot: Array  # (B,) int: the slot that changes
    g: Array  # (d, B) G⁻¹'s column of that slot
    g_kk: Array  # (B,) its diagonal entry


class _GIConsts(NamedTuple):
    """The problem data of :func:`_gi_solve`, batch-last."""

    C: Array  # (m, d, B) unit rows
    b: Array  # (m, B) their right-hand sides
    lo: Array  # (d, B) lower bounds
    hi: Array  # (d, B) upper bounds
    tol: Array  # (B,) violation tolerance


# Compaction of the active-set loop: once at most 1/COMPACT of a batch is still iterating, the live
# problems move into a batch COMPACT times smaller, down to MIN_COMPACT problems. Each level is a
# loop of its own in the compiled program; small batches (as inside a training step) use one.
COMPACT = 4
MIN_COMPACT = 128


def _gi_run(consts: _GIConsts, s: _GIState, boxed: bool, max_iter: int, compact: bool = True) -> _GIState:
    """Iterate until every problem has converged, moving the unfinished ones into a smaller batch
    whenever few enough remain (their iterates are unchanged by the move, so the result is the
    same as iterating the whole batch, at a cost that follows the mean number of steps)."""
    B = consts.tol.shape[0]
    sub = B // COMPACT
    nested = compact and sub >= MIN_COMPACT
    body = partial(_gi_step, consts, boxed)

    def go_on(s):
        live = jnp.sum(~s.done)
        return (s.it < max_iter) & (live > (sub if nested else 0))

    s = lax.while_loop(go_on, body, s)
    if not nested:
        return s

    def shrink(s):
        # at most `sub` problems are live; padding repeats index 0, whose copies (live or done)
        # evolve identically, so writing them back in any order gives the same values
        idx = jnp.nonzero(~s.done, size=sub, fill_value=0)[0]
        take = lambda x: x[..., idx] if x.ndim else x  # noqa: E731
        inner = _gi_run(jax.tree.map(take, consts), jax.tree.map(take, s), boxed, max_iter)
        return jax.tree.map(lambda x, y: x.at[..., idx].set(y) if x.ndim else y, s, inner)

    live = jnp.sum(~s.done)
    return lax.cond((live > 0) & (live <= sub) & (s.it < max_iter), shrink, lambda s: s, s)


def _eps(c: _GIConsts):
    return jnp.finfo(c.tol.dtype).eps


def _tolerance(c: _GIConsts, u):
    """The violation tolerance at iterate u: 1000 ulps of its magnitude, at least the floor
    ``c.tol`` (from û). A row that binds at u has ``|e_j| ≤ ‖u‖``, so u's magnitude bounds the
    rounding of every decision that matters; a scale from all right-hand sides (a far, irrelevant
    row with a large b) would let float32 accept box violations of whole units."""
    d = c.C.shape[1]
    return jnp.maximum(c.tol, TOLERANCES.ulps * _eps(c) * (1 + math.sqrt(d) * _argmax0(jnp.abs(u))[0]))


def _violations(c: _GIConsts, boxed: bool, u):
    """Every row's violation at u, ``(m [+ 2d], B)``."""
    viol = _sum(c.C * u[None], axis=1) - c.b
    return jnp.concatenate([viol, u - c.hi, c.lo - u]) if boxed else viol


def _select(viol, p_old, tol):
    """The row to add: the pending one, else the most violated (with a convergence flag)."""
    best, p_new = _argmax0(viol)
    pending = p_old >= 0
    return jnp.where(pending, p_old, p_new), ~pending & (best <= tol), best


def _gather(c: _GIConsts, boxed: bool, p):
    """Normal n and right-hand side of row p (a gather: 4x faster than a one-hot sum)."""
    m, d, _ = c.C.shape
    row = jnp.minimum(p, m - 1)
    n, b_p = _take0(c.C, row), _take0(c.b, row)
    if boxed:
        slots = jnp.arange(d)[:, None]
        up, down = p[None] == m + slots, p[None] == m + d + slots
        dtype = c.tol.dtype
        n = jnp.where(p >= m, up.astype(dtype) - down.astype(dtype), n)
        b_p = jnp.where(p >= m, _sum(jnp.where(up, c.hi, 0) - jnp.where(down, c.lo, 0), axis=0), b_p)
    return n, b_p


def _dot_n(N, n, u, b_p):
    """v = N n and the violation of row p."""
    return _sum(N * n[None], axis=1), _sum(n * u, axis=0) - b_p


def _solve_r(G, v):
    return _sum(G * v[None], axis=1)


def _null_z(N, n, r):
    z = n - _sum(N * r[:, None], axis=0)
    return z, _sum(z * z, axis=0)


def _steplength(c: _GIConsts, used, lam, done, r, zz, viol_p, converged, worst, tol):
    """Full step (add p), partial step (drop a row) or stop; and which slot changes."""
    _, d, B = c.C.shape
    eps, dtype = _eps(c), c.tol.dtype
    # ‖z‖² (squared sine of the angle to the active rows' span) below √eps counts as dependent:
    # adding a nearly dependent row would make G⁻¹ ill-conditioned, and later rank-1 downdates
    # would then cancel catastrophically
    independent = zz > jnp.sqrt(eps)
    t_full = jnp.where(independent, viol_p / jnp.where(independent, zz, 1), jnp.inf)
    blocking = used & (r > TOLERANCES.blocking * eps)
    ratio = jnp.where(blocking, lam / jnp.where(blocking, r, 1), jnp.inf)
    # the first slot with the least ratio; the first free slot (the last one if none is free)
    t_part, k_drop = jnp.full((B,), jnp.inf, dtype), jnp.zeros((B,), jnp.int32)
    free = jnp.full((B,), d - 1, jnp.int32)
    for k in reversed(range(d)):
        smaller = ratio[k] <= t_part
        t_part = jnp.where(smaller, ratio[k], t_part)
        k_drop = jnp.where(smaller, k, k_drop)
        free = jnp.where(used[k], free, k)
    t = jnp.minimum(t_full, t_part)
    live = ~done & ~converged
    # z = 0 and no multiplier can shrink: infeasible, unless every violation is at rounding
    # level (a row dependent on the active ones, e.g. the second half of an equality slab,
    # that the drift of the iterate pushed just past the tolerance)
    stuck = live & jnp.isinf(t)
    # (1e7 ulps of the scale in float64; in float32 that would be the whole scale, so there
    # at most √eps of it)
    noise = jnp.minimum(TOLERANCES.noise * tol, jnp.sqrt(eps) * tol / (TOLERANCES.ulps * eps))
    converged = converged | (stuck & (worst <= noise))
    stuck = stuck & ~converged
    move = live & ~stuck & ~converged
    add = move & (t_full <= t_part)
    return jnp.where(move, t, 0), move, add, jnp.where(add, free, k_drop), stuck, converged


def _column(G, slot):
    """Column ``G⁻¹[:, k]`` of the changing slot k (its row: G is exactly symmetric, since every
    update is a symmetric rank-1 term), and its diagonal entry."""
    g = _take0(G, slot)
    return g, _take0(g, slot)


def _update(s: _GIState, k: _Step) -> _GIState:
    """The iterate after step ``k``: u moved, G⁻¹ and the active rows updated by one rank-1 term."""
    d, B = s.u.shape
    slots = jnp.arange(d)[:, None]
    drop = k.move & ~k.add
    hit = (k.slot == slots) & k.move
    lam_p = s.lam_p + k.t
    # add: G⁻¹ += w wᵀ/‖z‖² with w = r − e_f; drop: G⁻¹ −= g gᵀ / g_kk. One rank-1 form.
    w = jnp.where(k.add, k.r - hit, k.g)
    coef = jnp.where(k.move, 1 / jnp.where(k.add, k.zz, jnp.where(k.move, -k.g_kk, 1)), 0)
    cleared = hit & drop  # keep a dropped row and column exactly 0
    # the changing slot is written in place (a scatter; out of range, so dropped, where nothing
    # moves) rather than all of N rewritten
    at = jnp.where(k.move, k.slot, d), jnp.arange(B)
    return s._replace(
        u=s.u - k.t * k.z,
        G=jnp.where(cleared[:, None] | cleared[None], 0, s.G + w[:, None] * w[None] * coef),
        N=s.N.at[at[0], :, at[1]].set(jnp.where(k.add, k.n, 0).T, mode="drop"),
        b_act=s.b_act.at[at].set(jnp.where(k.add, k.b_p, 0), mode="drop"),
        lam=jnp.where(hit, jnp.where(k.add, lam_p, 0), s.lam - k.t * k.r),
        used=jnp.where(hit, k.add, s.used),
        p=jnp.where(drop, k.p, -1).astype(jnp.int32),
        lam_p=jnp.where(drop, lam_p, 0),
    )


def _gi_step(c: _GIConsts, boxed: bool, s: _GIState) -> _GIState:
    """One step of :func:`_gi_solve` for the batch of ``c``, in stored stages (:func:`_stored`)."""
    keep = s.it >= 0  # always true, but only known at run time
    tol_u = _stored(keep, partial(_tolerance, c), s.u)
    viol = _stored(keep, partial(_violations, c, boxed), s.u)
    p, converged, worst = _stored(keep, _select, viol, s.p, tol_u)
    n, b_p = _stored(keep, partial(_gather, c, boxed), p)
    v, viol_p = _stored(keep, _dot_n, s.N, n, s.u, b_p)
    r = _stored(keep, _solve_r, s.G, v)
    z, zz = _stored(keep, _null_z, s.N, n, r)
    t, move, add, slot, stuck, converged = _stored(
        keep, partial(_steplength, c), s.used, s.lam, s.done, r, zz, viol_p, converged, worst, tol_u
    )
    g, g_kk = _stored(keep, _column, s.G, slot)
    s = _update(s, _Step(p, n, b_p, r, z, zz, t, move, add, slot, g, g_kk))
    return s._replace(done=s.done | converged | stuck, infeasible=s.infeasible | stuck, it=s.it + 1)


def _gi_solve(C, b, u0, lo, hi, tol, boxed, max_iter, compact=True):
    """Goldfarb-Idnani dual active set for ``min ½‖u − u0‖² s.t. C u ≤ b, lo ≤ u ≤ hi``.

    ``C: (m, d, B)`` unit rows, ``b: (m, B)``, ``u0, lo, hi: (d, B)``, ``tol: (B,)``; the box is
    left out when ``boxed`` is False; at most ``max_iter`` steps (:func:`solve` sets the bound). Returns
    ``u: (d, B)``, an infeasibility flag ``(B,)`` and the iteration count.

    Rows are numbered ``j < m`` (C), ``m + i`` (u_i ≤ hi_i), ``m + d + i`` (−u_i ≤ −lo_i). It starts
    at the unconstrained minimiser u0 with no active row. Each iteration either adds the most
    violated row p (full step) or drops the active row whose multiplier reaches zero first
    (partial step), moving along ``z = (I − Nᵀ G⁻¹ N) c_p`` by
    ``t = min(viol_p/‖z‖², min_{r_k>0} λ_k / r_k)`` with ``r = G⁻¹ N c_p``.

    Written for XLA on CPU (docs/measurements.md): the batch is the last, contiguous axis, so every
    operation runs element-wise across it; sums and argmaxes over the short axes (2-36) are
    unrolled adds and selects, and row lookups are gathers. The iteration is cut into stages
    whose results are stored (:func:`_stored`), since XLA would otherwise fuse each shared
    intermediate into all its consumers and recompute it there (up to d⁴ work per step).
    The batch shrinks as it converges (:func:`_gi_run`), so the cost follows the mean number of
    steps rather than the worst problem's.
    """
    _, d, B = C.shape
    dtype = C.dtype
    # the unconstrained minimiser with no active row (fewer steps than a start at the box
    # solution, most of whose bounds are dropped again; docs/measurements.md)
    u, used = u0, jnp.zeros((d, B), bool)
    N = G = jnp.zeros((d, d, B), dtype)
    b_act = lam = jnp.zeros((d, B), dtype)
    zero = jnp.zeros((B,), dtype)
    init = _GIState(
        u=u,
        N=N,
        b_act=b_act,
        G=G,
        lam=lam,
        used=used,
        p=jnp.full((B,), -1, jnp.int32),
        lam_p=zero,
        done=jnp.zeros((B,), bool),
        infeasible=jnp.zeros((B,), bool),
        it=jnp.zeros((), jnp.int32),
    )
    s = _gi_run(_GIConsts(C=C, b=b, lo=lo, hi=hi, tol=tol), init, boxed, max_iter, compact)
    # One refinement on the final active set removes the drift of the rank-1 updates:
    # u ← u − Nᵀ G⁻¹ (N u − b_act) restores N u = b_act exactly (to rounding). Stored in stages:
    # fused into one output, each coordinate would recompute all of it.
    keep = s.it >= 0
    resid = _stored(keep, lambda N, u, b: _sum(N * u[None], axis=1) - b, s.N, s.u, s.b_act)
    y = _stored(keep, lambda G, r: _sum(G * r[None], axis=1), s.G, jnp.where(s.used, resid, 0))
    return s.u - _sum(s.N * y[:, None], axis=0), s.infeasible, s.it
