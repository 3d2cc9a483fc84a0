"""The intersection's CBF rows: eq (39)-(42)'s per-vehicle and road rows, and the crossing
filter's rows, proven from what the ego sees (:func:`seen`) against the others' declared law."""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from cbfrl.envs.intersection.scene import (
    ACCEL_RANGE,
    EGO_PASSED_X,
    LANE_X,
    STOPPED,
    YIELD_AHEAD,
    Scenario,
    Traffic,
    advance,
    distances,
    executed,
    observe,
    others_accel,
    target_range,
    yield_braking,
)

Array = jax.Array


def barrier(sc: Scenario, s: Traffic) -> Array:
    """``(N,)``: eq (39) per surrounding vehicle."""
    dp, dv = s.p[1:] - s.p[0], s.v[1:] - s.v[0]
    d = jnp.linalg.norm(dp, axis=1)
    D = sc.safe_distance + sc.barrier_buffer
    return jnp.sqrt(2 * sc.tau_max * jnp.maximum(d - D, 1e-9)) + jnp.sum(dp * dv, axis=1) / d


def vehicle_rows(sc: Scenario, s: Traffic) -> tuple[Array, Array]:
    """Eq (41) (with the square root of the last term, see the module docstring): ``A (N, 2)``,
    ``b (N,)`` with ``A_i u_0 ≤ b_i`` equivalent to ``ḣ_i + ω h_i ≥ 0``."""
    dp, dv = s.p[1:] - s.p[0], s.v[1:] - s.v[0]
    d = jnp.linalg.norm(dp, axis=1)
    D = sc.safe_distance + sc.barrier_buffer
    pv = jnp.sum(dp * dv, axis=1)
    root = jnp.sqrt(2 * sc.tau_max * jnp.maximum(d - D, 1e-9))
    h = root + pv / d
    u_others = others_accel(sc, s)
    b = (
        jnp.sum(dp * u_others, axis=1)
        + sc.omega * h * d
        - pv**2 / d**2
        + jnp.sum(dv**2, axis=1)
        + sc.tau_max * pv / root
    )
    return dp, b


def road_rows(sc: Scenario, s: Traffic) -> tuple[Array, Array]:
    """Eq (42)'s ``Ā u ≤ b̄``, exact for the held-input step: the lane edges
    ``h± = w ∓ (y + T v_y)`` with ``h(x') ≥ (1 − γ) h(x)``, ``0 ≤ v_x + u_x dt ≤ v_max`` and
    ``|v_y + u_y dt| ≤ v_lateral_max``."""
    dt, T, w, g = sc.dt, sc.lane_lookahead, sc.lane_half_width, sc.lane_rate
    y, vy, vx = s.p[0, 1], s.v[0, 1], s.v[0, 0]
    # y' + T vy' = (y + vy dt + T vy) + (dt²/2 + T dt) u_y
    k = dt**2 / 2 + T * dt
    free = y + vy * dt + T * vy
    h_up, h_lo = w - (y + T * vy), w + (y + T * vy)
    A = jnp.array([[0.0, k], [0.0, -k], [dt, 0.0], [-dt, 0.0], [0.0, dt], [0.0, -dt]])
    lat = sc.v_lateral_max
    b = jnp.stack([w - free - (1 - g) * h_up, w + free - (1 - g) * h_lo, sc.v_max - vx, vx, lat - vy, lat + vy])
    return A, b


ROW_BOUND_FACTOR = 2.0
"""Every row of :func:`rows` is in input units, ``‖A_j‖ = 1`` (or 0) and ``|b_j| ≤ 2 τ_max``: a
``b_j`` above τ_max√2 never binds in the box and one below −τ_max√2 is infeasible in it, so the
clip changes no feasible set."""


def vehicle_rows_bounded(sc: Scenario, s: Traffic) -> tuple[Array, Array]:
    """Eq (41) divided by ‖Δp_i‖ (a unit normal, b in m/s²) where ‖Δp_i‖ > D; within D, where
    eq (39) is undefined (the ego is already inside the barrier's margin),
    ``Δp̂_iᵀ u_0 ≤ Δp̂_iᵀ u_i``: the ego's acceleration does not close the gap faster than the
    other's. Just outside D, eq (41)'s term in 1/√(‖Δp‖ − D) is large; :func:`rows` clips b to
    ±2 τ_max, which keeps every feasible set in the box as it is (:data:`ROW_BOUND_FACTOR`)."""
    A, b = vehicle_rows(sc, s)
    d = distances(s)
    unit = A / d[:, None]
    inside = jnp.sum(unit * others_accel(sc, s), axis=1)
    return unit, jnp.where(d > sc.safe_distance + sc.barrier_buffer, b / d, inside)


GO_MARGIN = 0.05
"""The go proof's zones reach this much further (m), so that a proof holds for inputs within
:data:`STOP_SLACK` of the proven one; where no proof with it exists, one without it still lets
the ego go on at full acceleration (the inputs' slack moves a 5 s path by under 1 mm)."""
STOP_TOLERANCE = 0.01
"""The stop set is ``h_s ≥ −`` this (m, inside the 0.25 m ``zone_margin``): an ego brought to rest
on X_e by the stop row's slack, or by float32 rounding, stays in it."""
STOP_SLACK = 1e-3
"""The stop row admits u_x up to u_lo + this (m/s²) at least, and the go row down to u_go − this,
so that the projection's margin on the rows cannot make the full brake (or the full acceleration)
infeasible; it moves the ego by at most 1e-3 × dt² m a step, negligible beside ``zone_margin``."""


YIELDER_GAP = 0.1
"""A surrounding vehicle seen more than this (m/s) below the lowest speed it may track
(:func:`target_range`) is a yielding one: by the declared law, a vehicle that does not yield
starts at its preferred speed and tracks its targets without overshoot, so it never gets below
the lowest (this gap covers float32)."""


class Seen(NamedTuple):
    """What the crossing filter measures of a scene: every vehicle's position and velocity, the
    ego first (no intention, preferred speed or future behaviour)."""

    p: Array
    v: Array


def seen(sc: Scenario, s: Traffic) -> Seen:
    """The scene as the filter measures it: the exact current positions and velocities
    (``filter_sees="state"``, a perception stack's estimate taken as exact), or the noisy
    observation that the policy gets (``"observation"``)."""
    if sc.filter_sees == "state":
        return Seen(s.p, s.v)
    o = observe(sc, s).reshape(-1, 4)
    return Seen(jnp.concatenate([o[:1, :2], o[1:, :2] + o[0, :2]]), o[:, 2:])


class _Zones(NamedTuple):
    """The crossing filter's geometry for the vehicles seen: each one's lane, its signed
    progress q along its travel direction (the crossing's centre at q = 0) and its speed."""

    lane_x: Array
    q: Array
    speed: Array
    Z: float
    Y: float


def _zones(sc: Scenario, view: Seen) -> _Zones:
    # a vehicle's lane and direction are where it drives: the northbound lane is x = +LANE_X
    north = view.p[1:, 0] > 0
    sign = jnp.where(north, 1.0, -1.0)
    Z = sc.safe_distance + sc.zone_margin
    return _Zones(
        jnp.where(north, LANE_X, -LANE_X),
        sign * view.p[1:, 1],
        jnp.maximum(sign * view.v[1:, 1], 0.0),
        Z,
        Z + sc.lane_half_width + 0.5,
    )


def bounded_go(sc: Scenario, view: Seen) -> Callable[[Array, float], Array]:
    """The honest go proof: ``go_ok(u, eps)``, whether the ego, with u_x = u for one step and
    full acceleration (within v_max) after it, clears every pending zone within ``horizon_go``
    steps whatever the others' hidden intentions are, within the declared law.

    Each other vehicle's progress q is bounded by two trajectories from its seen (q, speed):

    * the fastest, ``a = clip(t_max − w, −6, 3)`` (the law's acceleration for the largest speed it
      may track, :func:`target_range`): every law's acceleration is at most this, and the step
      ``(q, w) ↦ (q + w dt + ½ a dt², w + a dt)`` is monotone in (q, w), so the true
      trajectory stays below it (a comparison argument, step by step). A vehicle seen more than
      :data:`YIELDER_GAP` below the lowest target speed t_min is a yielding one: while the ego
      has not passed ``EGO_PASSED_X`` on its planned path and the vehicle is more than
      ``YIELD_AHEAD`` before the crossing, its law is the braking law alone
      (:func:`yield_braking`, then held at rest), whatever its target speed (every target is
      above its speed, so ``min(braking, track)`` is the braking); that part of its trajectory
      is exact.
    * the slowest: a vehicle more than ``YIELD_AHEAD`` before the crossing may be a yielding
      one that stops, so while the ego waits it is held where it is (vehicles never reverse);
      otherwise ``a = clip(t_min − w, −6, 3)``, the law for the smallest target speed, a lower
      bound by the same argument.

    Vehicle i conflicts at a step where the ego's x is within Z of its lane and its bounds
    [q_lo, q_hi] meet (−Y, Y); it is pending while q_lo < Y and the ego's x is below X_i + Z.
    Only positions and velocities are read (:class:`Seen`)."""
    a, dt = sc.tau_max, sc.dt
    zones = _zones(sc, view)
    lane_x, Z, Y = zones.lane_x, zones.Z, zones.Y
    (a_min, a_max), (t_min, t_max) = ACCEL_RANGE, target_range(sc)
    yielder = zones.speed < t_min - YIELDER_GAP

    def move(q, w, acc):
        return q + w * dt + 0.5 * acc * dt**2, w + acc * dt

    def others(c, ego_x):
        q_lo, w_lo, q_hi, w_hi = c
        waiting = ego_x < EGO_PASSED_X
        braking = jnp.where(w_hi < STOPPED, -w_hi / dt, jnp.maximum(yield_braking(w_hi, -q_hi), a_min))
        held = yielder & waiting & (-q_hi > YIELD_AHEAD)
        q_hi, w_hi = move(q_hi, w_hi, jnp.where(held, braking, jnp.clip(t_max - w_hi, a_min, a_max)))
        hold = waiting & (-q_lo > YIELD_AHEAD)
        q_lo1, w_lo1 = move(q_lo, w_lo, jnp.clip(t_min - w_lo, a_min, a_max))
        # a yielding vehicle's exact path (while held) is its own lower bound too
        q_lo1, w_lo1 = jnp.where(held, q_hi, q_lo1), jnp.where(held, w_hi, w_lo1)
        q_lo, w_lo = jnp.where(hold & ~held, q_lo, q_lo1), jnp.where(hold & ~held, 0.0, w_lo1)
        return q_lo, w_lo, q_hi, w_hi

    def ego(x, vx, u):
        u = jnp.maximum(jnp.clip(u, -a, a), -vx / dt)  # as executed: no reversing
        return x + vx * dt + 0.5 * u * dt**2, vx + u * dt

    def pending(x, q_lo, eps):
        return (q_lo < Y + eps) & (x < lane_x + Z + eps)

    def conflict(x, q_lo, q_hi, eps):
        return jnp.any((jnp.abs(x - lane_x) < Z + eps) & (q_hi > -Y - eps) & (q_lo < Y + eps))

    def go_ok(u, eps):
        def body(c, _):
            x, vx, bounds, failed, done = c
            q_lo, _, q_hi, _ = bounds
            failed = failed | (~done & conflict(x, q_lo, q_hi, eps))
            done = done | ~jnp.any(pending(x, q_lo, eps))
            u_go = jnp.minimum(a, (sc.v_max - vx) / dt)
            return (*ego(x, vx, u_go), others(bounds, x), failed, done), None

        x, vx = view.p[0, 0], jnp.maximum(view.v[0, 0], 0.0)
        bounds = others((zones.q, zones.speed, zones.q, zones.speed), x)
        first = (*ego(x, vx, u), bounds, jnp.array(False), jnp.array(False))
        (x, _, (q_lo, *_), failed, done), _ = jax.lax.scan(body, first, None, sc.horizon_go)
        return (done | ~jnp.any(pending(x, q_lo, eps))) & ~failed

    return go_ok


def _oracle_go(sc: Scenario, s: Traffic) -> Callable[[Array, float], Array]:
    """The go proof with foresight (``filter="oracle"``, an ablation): the others moved by their
    own law, hidden intentions and future behaviour changes included (:func:`others_accel`)."""
    a, dt = sc.tau_max, sc.dt
    zones = _zones(sc, Seen(s.p, s.v))
    lane_x, Z, Y = zones.lane_x, zones.Z, zones.Y

    def pending(st: Traffic, eps=0.0) -> Array:
        vehicle_past = st.heading[:, 1] * st.p[1:, 1] >= Y + eps
        return ~vehicle_past & (st.p[0, 0] < lane_x + Z + eps)

    def conflict(st: Traffic, eps=0.0) -> Array:
        return jnp.any((jnp.abs(st.p[0, 0] - lane_x) < Z + eps) & (jnp.abs(st.p[1:, 1]) < Y + eps))

    def go_ok(u, eps):
        def body(c, _):
            st, failed, done = c
            failed = failed | (~done & conflict(st, eps))
            done = done | ~jnp.any(pending(st, eps))
            u_go = executed(sc, st, jnp.stack([jnp.minimum(a, (sc.v_max - st.v[0, 0]) / dt), 0.0]))
            return (advance(sc, st, u_go), failed, done), None

        first = advance(sc, s, executed(sc, s, jnp.stack([u, 0.0])))
        (last, failed, done), _ = jax.lax.scan(body, (first, jnp.array(False), jnp.array(False)), None, sc.horizon_go)
        return (done | ~jnp.any(pending(last, eps))) & ~failed

    return go_ok


def crossing_rows(sc: Scenario, s: Traffic, u_nom: Array) -> tuple[Array, Array]:
    """The crossing filter's rows ``A u ≤ b``, a barrier along the ego's lane.

    Zones: vehicle i (on the lane x = X_i, heading ±y) and the ego conflict while
    ``|x_0 − X_i| < Z`` and ``|y_i| < Z + w + ½`` (Z = D_s + ``zone_margin``, w the lane's half
    width: the ego's own |y| ≤ w + ½), which covers every centre distance below D_s. Vehicle i is
    *pending* until the ego is past its zone (x_0 ≥ X_i + Z) or it is past the ego's lane.

    * **Stop**: ``h_s = X_e − x_0 − v_x² / (2 τ_max) ≥ 0``, X_e = min over pending vehicles of
      X_i − Z: full braking stops the ego before every zone still to be crossed, where no one
      can reach it (the others never reverse). Under u_x = −τ_max, h_s(x') = h_s(x) exactly, so
      the set is invariant. The row is ``h_s(x') ≥ min((1 − γ) h_s(x), h_s(x'(u_lo)))``
      (γ = ``lane_rate``), aimed τ_max dt²/8 short of X_e (the step that brings the ego to rest
      travels that much further than the braking curve), with h_s(x'(u)) replaced by its chord
      over ``[u_lo, u_hi]`` (the speed rows' range of u_x): h_s(x'(u)) is concave in u, so the
      chord is a lower bound and the row is conservative, and u_lo always satisfies it. It reads
      the vehicles' positions alone.
    * **Go**: from the state after this step, full acceleration (within v_max) takes the ego past
      every pending zone within ``horizon_go`` steps with no conflict, for every behaviour of the
      others within their declared law (:func:`bounded_go`; with ``filter="oracle"``, for their
      actual future, :func:`_oracle_go`). Checked for the proposal's own u_x and for
      ``go_candidates`` inputs from u_lo to u_hi; the row is ``u_x ≥ u_go`` (or ``u_x ≤ u_go``),
      u_go the proven input nearest the proposal, on the side that makes the proposal's
      projection u_go itself (the proposal, where it is proven), so every executed input of this
      mode was proven (within a slack). The go set is invariant too: the full-acceleration
      plan from the next state is the tail of this one, and the others' bounds from the state
      they reach lie within the bounds they were proven against; u_hi is a candidate.

    The safe set is the union of the two, and the projection onto a union is the nearer of the
    projections onto its parts: the row is the go row where it is proven and moves the proposal
    ``u_nom`` no more than the stop row would (or the stop set is lost), otherwise the stop row.
    Neither holds: the row ``u_x ≤ u_lo − 1``, which no executable input meets, so the QP reports
    infeasible and its least-violation input is the full brake. No pending vehicle: the null row
    ``0 ≤ 2 τ_max``. One row (``A (1, 2)``). The default filter reads :func:`seen` alone."""
    a, dt = sc.tau_max, sc.dt
    view = Seen(s.p, s.v) if sc.filter == "oracle" else seen(sc, s)
    go_ok = _oracle_go(sc, s) if sc.filter == "oracle" else bounded_go(sc, view)
    zones = _zones(sc, view)
    lane_x, Z = zones.lane_x, zones.Z

    x, vx = view.p[0, 0], jnp.maximum(view.v[0, 0], 0.0)
    u_lo, u_hi = jnp.maximum(-a, -vx / dt), jnp.clip((sc.v_max - vx) / dt, -a, a)
    u_hi = jnp.maximum(u_hi, u_lo)
    wait = (zones.q < zones.Y) & (x < lane_x + Z)  # the pending vehicles
    x_e = jnp.min(jnp.where(wait, lane_x - Z, jnp.inf))

    # the row aims a little short of X_e: the step that brings the ego to rest (u_x = −v_x/dt
    # rather than −τ_max) travels up to τ_max dt²/8 further than the braking curve
    x_row = x_e - (a * dt**2 / 8 + STOP_SLACK)

    def h_stop_after(u):  # the row's h_s at the next state for u_x = u (within [u_lo, u_hi])
        x1, v1 = x + vx * dt + 0.5 * u * dt**2, jnp.maximum(vx + u * dt, 0.0)
        return x_row - x1 - v1**2 / (2 * a)

    h_s = x_e - x - vx**2 / (2 * a)
    g_lo, g_hi = h_stop_after(u_lo), h_stop_after(u_hi)
    slope = (g_hi - g_lo) / jnp.maximum(u_hi - u_lo, 1e-6)
    need = jnp.minimum((1 - sc.lane_rate) * (x_row - x - vx**2 / (2 * a)), g_lo)
    b_stop = jnp.where(slope < -1e-12, u_lo + (need - g_lo) / jnp.minimum(slope, -1e-12), 2 * a)
    b_stop = jnp.maximum(b_stop, u_lo + STOP_SLACK)  # u_lo itself stays feasible under the QP's margin

    # the proposal's own u_x, and a grid from the lowest to the highest executable input
    u_hat = jnp.clip(u_nom[0], u_lo, u_hi)
    candidates = jnp.concatenate([u_hat[None], jnp.linspace(u_lo, u_hi, sc.go_candidates)])
    proven = jax.vmap(lambda u: go_ok(u, GO_MARGIN))(candidates)
    stop = jnp.isfinite(x_e) & (h_s >= -STOP_TOLERANCE)
    # the executed input is within STOP_SLACK of the proven one, so a proof with no room to spare
    # may not be found again at the next step: there, with the stop set lost, full acceleration
    # is proven without the margin (never a new decision to go)
    rescue = ~jnp.any(proven) & ~stop & go_ok(u_hi, 0.0)
    proven = proven.at[-1].set(proven[-1] | rescue)
    go = jnp.any(proven)
    target = candidates[jnp.argmin(jnp.where(proven, jnp.abs(candidates - u_hat), jnp.inf))]
    # QP (43) over the union of the two sets is the nearer of the two projections: the mode whose
    # rows move the proposal less (the other rows are common to both)
    use_go = go & ((jnp.abs(target - u_hat) <= jnp.maximum(u_hat - b_stop, 0.0)) | ~stop)
    none = ~jnp.any(wait)
    # go: one row on the side of the proposal that the target lies on, so the projection of the
    # proposal onto it is the target itself (u_x ≥ target when target ≥ û, u_x ≤ target otherwise)
    up = target >= u_hat
    side = jnp.where(use_go, jnp.where(up, -1.0, 1.0), 1.0)
    b_go = jnp.where(up, STOP_SLACK - target, target + STOP_SLACK)
    b = jnp.where(none, 2 * a, jnp.where(use_go, b_go, jnp.where(stop, b_stop, u_lo - 1.0)))
    return jnp.where(none, 0.0, side) * jnp.array([[1.0, 0.0]]), b[None]


def rows(sc: Scenario, s: Traffic, u_nom: Array | None = None) -> tuple[Array, Array]:
    """All of QP (43)'s rows, ``(rows, 2)``, ``(rows,)``, in input units (see
    :data:`ROW_BOUND_FACTOR`): the vehicles' (:func:`crossing_rows` at the proposal ``u_nom``,
    zero when None, or :func:`vehicle_rows_bounded`), the road's (:func:`road_rows`, each row
    divided by its normal's length), and the direction bound ``|u_y| ≤ τ_max sin ϕ_max``: the
    convex hull of the paper's input set ``τ ∈ [−τ_max, τ_max], |ϕ| ≤ ϕ_max`` (a double cone,
    not convex; the hull keeps braking and accelerating in one convex set) within the box."""
    u_nom = jnp.zeros(2) if u_nom is None else jnp.asarray(u_nom)
    if u_nom.shape != (2,):
        raise ValueError(f"u_nom must be one proposed input of shape (2,), got {u_nom.shape}")
    if sc.filter in ("crossing", "oracle"):
        A1, b1 = crossing_rows(sc, s, u_nom)
    else:
        A1, b1 = vehicle_rows_bounded(sc, s)
    A2, b2 = road_rows(sc, s)
    scale = jnp.linalg.norm(A2, axis=1)
    A2, b2 = A2 / scale[:, None], b2 / scale
    lateral = sc.tau_max * jnp.sin(jnp.deg2rad(sc.cone)) if 0 < sc.cone < 90 else 2 * sc.tau_max
    A3, b3 = jnp.array([[0.0, 1.0], [0.0, -1.0]]), jnp.full(2, lateral)
    bound = ROW_BOUND_FACTOR * sc.tau_max
    return jnp.concatenate([A1, A2, A3]), jnp.clip(jnp.concatenate([b1, b2, b3]), -bound, bound)
