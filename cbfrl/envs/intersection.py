"""The unsignalized intersection of §5.4 (eq 37-43) in pure JAX, also behind the Gymnasium API.

Scene. Two roads cross at the origin. The ego (vehicle 0) drives east in its lane (y = 0) from
x ≈ −25 m and succeeds once x ≥ ``goal_x``; ``n_others`` surrounding vehicles cross north- or
southbound (lanes x = ±1.75 m). Every vehicle is a double integrator (eq 37), state
``(p, v) ∈ R⁴``, ``p' = p + v dt + ½ u dt²``, ``v' = v + u dt`` (exact for an input held over the
step). The paper's ``(x, y, ρ, φ)`` is this state with v in polar form.

Surrounding vehicles have hidden intentions drawn per episode: a goal direction (north or south),
a preferred speed in [5, 10] m/s, and with probability ``yield_prob`` the intention to yield:
such a vehicle brakes to stop 8 m before the crossing while the ego has not passed it. Otherwise
it tracks its preferred speed (gain 1/s, accelerations in [−6, 3] m/s²). Noise (the paper's
"different types of noise"), as scenario fields: ``obs_noise`` (Gaussian on every observed
position, m, and velocity, m/s) and ``behaviour_noise`` (at a hidden random time a vehicle's
preferred speed jumps by a normal draw of this std, m/s, clipped to [1, 14]).

What the ego's filter may know. The others' law (:func:`others_accel`) is declared: its form and
the ranges of its parameters (:data:`ACCEL_RANGE`, :func:`target_range`, the yielding rule). Its
drawn parameters (who yields, the preferred speeds, when and to what a behaviour changes) are
hidden from the ego *and its filter*: the default filter reads the vehicles' current positions
and velocities alone (:func:`seen`) and proves its go part against every behaviour the declared
law allows (:func:`_bounded_go`). ``filter="oracle"`` proves it on the others' actual future
instead, an ablation that shows what foresight is worth.

The ego's input is its acceleration ``u ∈ [−τ_max, τ_max]²`` (eq 43's variable; the paper's
``(τ, ϕ)`` is u's polar form, ``u = τ (cos ϕ, sin ϕ)``, so the policy, the QP, the compensator and
the likelihood ratio all live in one space); it brakes to a stop but does not reverse (the
forward deceleration is cut at v_x = 0, as the speed row ``v_x' ≥ 0`` asks). Outcomes: success
(``terminated``), collision (a centre distance below ``safe_distance`` D_s: ``violated``,
cost 1), or the time limit. Reward: progress ``v_x dt / 10`` per step, a bonus of 5 on success,
minus ``1e-3 ‖u‖²``.

Barrier and rows. Per surrounding vehicle, eq (39):
``h_i = √(2 τ_max (‖Δp_i‖ − D)) + Δp_iᵀΔv_i / ‖Δp_i‖`` with ``Δp_i = p_i − p_0``,
``Δv_i = v_i − v_0`` and D = D_s + ``barrier_buffer`` (a buffer for the discrete steps), and the
condition ``ḣ_i + ω h_i ≥ 0`` as the row ``Δp_iᵀ u_0 ≤ b_i`` of eq (41) (:func:`vehicle_rows`;
``tests/test_intersection.py`` checks it against autodiff of h through
:func:`cbfrl.barriers.cbf_rows`). Eq (40)-(41) print the last term of ``b_i`` as
``τ Δpᵀ Δv / (√2 τ (‖Δp‖ − D))``; differentiating (39) gives ``τ Δpᵀ Δv / √(2 τ (‖Δp‖ − D))``, which
the code uses. Eq (42)'s further rows ``Ā_j u ≤ b̄_j`` (:func:`road_rows`): the lane's two edges,
as discrete-time conditions on ``w ∓ (y + T v_y)``, and the ego's speed ``0 ≤ v_x' ≤ v_max``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, NamedTuple

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from cbfrl.checks import check_literals
from cbfrl.envs.base import Box, SafeTask, Step

Array = jax.Array
LANE_X = 1.75
"""The crossing lanes' x (northbound +, southbound −)."""
STOP_GAP = 8.0
"""A yielding vehicle stops this far before the crossing."""


@dataclass(frozen=True)
class Scenario:
    """The intersection's settings (hashable: a static argument of ``jit``)."""

    n_others: int = 3
    dt: float = 0.1
    horizon: int = 150
    """Steps per episode (15 s)."""
    tau_max: float = 5.0
    """The input box ‖u‖∞ ≤ τ_max (m/s²), also the braking of eq (39)."""
    safe_distance: float = 3.0
    """D_s: centre distances below it are collisions."""
    barrier_buffer: float = 1.0
    """D = D_s + this in the barrier: the continuous-time condition is enforced at discrete steps."""
    omega: float = 2.0
    """κ(h) = ω h (eq 40)."""
    lane_half_width: float = 1.5
    lane_lookahead: float = 0.5
    """T of the lane barrier w ∓ (y + T v_y)."""
    lane_rate: float = 0.5
    """γ of the lane rows' discrete-time condition."""
    v_max: float = 15.0
    v_lateral_max: float = 1.0
    """|v_y| ≤ this (m/s), a row of eq (42): with the direction bound's lateral braking
    τ_max sin ϕ_max, the lane rows stay feasible (invariant) only for lateral speeds up to
    about (τ_max sin ϕ_max (dt²/2 + T dt)) / dt (1.4 m/s here)."""
    goal_x: float = 20.0
    yield_prob: float = 0.3
    obs_noise: float = 0.0
    behaviour_noise: float = 0.0
    filter: Literal["crossing", "oracle", "eq39"] = "crossing"
    """The vehicle part of QP (43): "crossing", a barrier along the ego's own lane that keeps it
    able to stop before every conflict zone still to be crossed or to clear them all first,
    proven against every behaviour of the others within their declared law, from their seen
    positions and velocities alone (:func:`crossing_rows`; control-invariant for the ego's real
    input set); "oracle", the same with the go part proven on the others' actual future (their
    hidden intentions and behaviour changes: an ablation, not a deployable filter); or "eq39",
    the paper's per-vehicle rows of eq (39)-(41) (:func:`vehicle_rows`), whose u_i are the
    others' current accelerations."""
    filter_sees: Literal["state", "observation"] = "state"
    """What the "crossing" filter measures (:func:`seen`): the exact current positions and
    velocities, or the noisy observation the policy gets (``obs_noise``)."""
    zone_margin: float = 0.25
    """The crossing filter's zones reach this far beyond D_s (m): float32 and the discrete steps."""
    horizon_go: int = 50
    """Steps the crossing filter looks ahead to prove that the ego clears the zones (5 s)."""
    go_candidates: int = 6
    """Inputs u_x the crossing filter tries for the clearing (go) mode besides the proposal's,
    evenly from the lowest to the highest the speed rows allow."""
    cone: float = 30.0
    """The paper's input direction bound |ϕ| ≤ this (degrees, §5.4: π/6): QP (43) gets its convex
    hull, |u_y| ≤ τ_max sin ϕ_max (0 or 90: no such rows)."""

    def __post_init__(self):
        check_literals(self)
        checks = {
            "n_others": self.n_others >= 1,
            "dt": self.dt > 0,
            "horizon": self.horizon >= 1,
            "tau_max": self.tau_max > 0,
            "safe_distance": self.safe_distance > 0,
            "barrier_buffer": self.barrier_buffer >= 0,
            "omega": self.omega > 0,
            "lane_half_width": self.lane_half_width > 0,
            "lane_lookahead": self.lane_lookahead >= 0,
            "lane_rate": 0 < self.lane_rate <= 1,
            "v_max": self.v_max > 0,
            "v_lateral_max": self.v_lateral_max > 0,
            "goal_x": self.goal_x > 0,
            "yield_prob": 0 <= self.yield_prob <= 1,
            "obs_noise": self.obs_noise >= 0,
            "behaviour_noise": self.behaviour_noise >= 0,
            "zone_margin": self.zone_margin >= 0,
            "horizon_go": self.horizon_go >= 1,
            "go_candidates": self.go_candidates >= 2,
            "cone": 0 <= self.cone <= 90,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid Scenario field(s) {bad}: {self}")

    @property
    def rows(self) -> int:
        """Rows of the QP (43): the vehicles' (one for "crossing" and "oracle", one per surrounding
        vehicle for "eq39"), then 2 lane edges, 2 speed bounds, 2 lateral speed bounds and 2 direction (cone)
        bounds."""
        return (self.n_others if self.filter == "eq39" else 1) + 8


class Traffic(NamedTuple):
    """The state: observable kinematics and the others' hidden intentions."""

    p: Array
    """``(N+1, 2)`` positions, the ego first."""
    v: Array
    """``(N+1, 2)`` velocities."""
    heading: Array
    """``(N, 2)`` the others' unit travel directions (their goal direction)."""
    v_pref: Array
    yields: Array
    switch_t: Array
    """Step at which a vehicle's preferred speed becomes ``v_switch`` (behaviour noise)."""
    v_switch: Array
    t: Array
    u_prev: Array
    """The ego's last executed input (for the jerk index)."""
    noise: Array
    """``(N+1, 4)`` this step's observation noise (unit normal draws)."""
    key: Array
    """Raw PRNG key of the next step's observation noise."""


def reset(sc: Scenario, key: Array) -> Traffic:
    """An initial scene: the ego 20-30 m before the crossing at 4-8 m/s; each other vehicle placed
    to reach the crossing near the ego's arrival time (so that they conflict), two per lane spaced
    by at least 1.5 s."""
    ks = jax.random.split(key, 9)
    n = sc.n_others
    x0 = jax.random.uniform(ks[0], (), minval=-30.0, maxval=-20.0)
    speed0 = jax.random.uniform(ks[1], (), minval=4.0, maxval=8.0)
    t_ego = -x0 / speed0
    north = (jnp.arange(n) % 2 == 0) ^ jax.random.bernoulli(ks[2])
    heading = jnp.stack([jnp.zeros(n), jnp.where(north, 1.0, -1.0)], axis=1)
    v_pref = jax.random.uniform(ks[3], (n,), minval=PREF_RANGE[0], maxval=PREF_RANGE[1])
    rank = jnp.arange(n) // 2  # order within a lane
    offset = jax.random.uniform(ks[4], (n,), minval=-2.0, maxval=0.0) + rank * 2.0
    dist = jnp.clip(v_pref * (t_ego + offset), 10.0, 70.0) + rank * 10.0  # before the crossing
    lane_x = jnp.where(north, LANE_X, -LANE_X)
    p_others = jnp.stack([lane_x, -heading[:, 1] * dist], axis=1)
    p = jnp.concatenate([jnp.stack([x0, 0.0])[None], p_others])
    v = jnp.concatenate([jnp.stack([speed0, 0.0])[None], heading * v_pref[:, None]])
    yields = jax.random.bernoulli(ks[5], sc.yield_prob, (n,))
    switch_t = jax.random.randint(ks[6], (n,), 10, sc.horizon)
    v_switch = jnp.clip(v_pref + sc.behaviour_noise * jax.random.normal(ks[7], (n,)), *TARGET_RANGE)
    k_noise, k_next = jax.random.split(ks[8])
    return Traffic(
        p,
        v,
        heading,
        v_pref,
        yields,
        switch_t,
        v_switch,
        jnp.zeros((), jnp.int32),
        jnp.zeros(2),
        jax.random.normal(k_noise, (n + 1, 4)),
        jax.random.key_data(k_next),
    )


ACCEL_RANGE = (-6.0, 3.0)
"""The surrounding vehicles' accelerations (m/s²), part of their declared law."""
PREF_RANGE = (5.0, 10.0)
"""The surrounding vehicles' preferred speeds (m/s), drawn uniformly; each starts at its own."""
TARGET_RANGE = (1.0, 14.0)
"""Every speed a surrounding vehicle may track after a behaviour change (m/s), the preferred
speed plus a normal draw of std ``behaviour_noise``, clipped to this range."""


def target_range(sc: Scenario) -> tuple[float, float]:
    """The speeds a surrounding vehicle may ever track in scenes of ``sc``, as the scene declares
    them: the preferred speeds' range, widened to :data:`TARGET_RANGE` where behaviour changes
    happen (``behaviour_noise > 0``: a normal draw reaches either end of the clip)."""
    return TARGET_RANGE if sc.behaviour_noise > 0 else PREF_RANGE


YIELD_AHEAD = STOP_GAP - 1.0
"""A yielding vehicle brakes only while more than this far before the crossing's centre (m)."""
EGO_PASSED_X = LANE_X + 1.0
"""Yielding vehicles wait while the ego's x is below this (m): the ego has not passed the lanes."""
STOPPED = 0.1
"""A yielding vehicle below this speed (m/s) is held at rest."""


def yield_braking(speed: Array, ahead: Array) -> Array:
    """A yielding vehicle's braking law: the deceleration that stops it ``STOP_GAP`` before the
    crossing's centre, from its speed and its distance ``ahead`` before it."""
    return -(speed**2) / (2 * jnp.maximum(ahead - STOP_GAP, 0.5))


def others_accel(sc: Scenario, s: Traffic) -> Array:
    """``(N, 2)``: the surrounding vehicles' accelerations, a function of the state (their hidden
    intentions included)."""
    speed = jnp.sum(s.v[1:] * s.heading, axis=1)
    ahead = -jnp.sum(s.p[1:] * s.heading, axis=1)  # distance before the crossing's centre
    target = jnp.where(s.t >= s.switch_t, s.v_switch, s.v_pref)
    track = 1.0 * (target - speed)
    ego_waiting = s.p[0, 0] < EGO_PASSED_X  # the ego has not passed the crossing lanes
    yielding = s.yields & ego_waiting & (ahead > YIELD_AHEAD)
    a = jnp.where(yielding, jnp.minimum(yield_braking(speed, ahead), track), track)
    a = jnp.where(yielding & (speed < STOPPED), -speed / sc.dt, a)  # stopped: stay stopped
    return jnp.clip(a, *ACCEL_RANGE)[:, None] * s.heading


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


def _bounded_go(sc: Scenario, view: Seen) -> Callable[[Array, float], Array]:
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
      others within their declared law (:func:`_bounded_go`; with ``filter="oracle"``, for their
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
    go_ok = _oracle_go(sc, s) if sc.filter == "oracle" else _bounded_go(sc, view)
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


def distances(s: Traffic) -> Array:
    return jnp.linalg.norm(s.p[1:] - s.p[0], axis=1)


def executed(sc: Scenario, s: Traffic, u: Array) -> Array:
    """The ego's input as the car executes it: clipped to the box, and its forward deceleration
    cut at v_x = 0 (a car brakes to a stop, it does not reverse)."""
    u = jnp.clip(u, -sc.tau_max, sc.tau_max)
    return u.at[..., 0].set(jnp.maximum(u[..., 0], -s.v[0, 0] / sc.dt).astype(u.dtype))


def advance(sc: Scenario, s: Traffic, u: Array) -> Traffic:
    """The kinematics of one step (eq 37, exact for inputs held over the step) with the ego's
    executed input u: positions, velocities, time and ``u_prev`` (the noise is left as it is)."""
    acc = jnp.concatenate([u[None], others_accel(sc, s)])
    p = s.p + s.v * sc.dt + 0.5 * acc * sc.dt**2
    return s._replace(p=p, v=s.v + acc * sc.dt, t=s.t + 1, u_prev=u)


def step(sc: Scenario, s: Traffic, u: Array, t: Array | int = 0) -> Step:
    """One step with the ego's input u (clipped to the box)."""
    u = executed(sc, s, u)
    moved = advance(sc, s, u)
    p, v = moved.p, moved.v
    key = jax.random.wrap_key_data(s.key)
    k_noise, k_next = jax.random.split(key)
    nxt = moved._replace(noise=jax.random.normal(k_noise, s.noise.shape), key=jax.random.key_data(k_next))
    collided = jnp.any(distances(nxt) < sc.safe_distance)
    success = p[0, 0] >= sc.goal_x
    reward = v[0, 0] * sc.dt / 10.0 + jnp.where(success & ~collided, 5.0, 0.0) - 1e-3 * jnp.sum(u**2)
    return Step(nxt, reward, success & ~collided, collided, collided * 1.0)


def crossing_rule(sc: Scenario, obs: Array, accel: float = 3.0, gap: float = 1.0, stop_x: float = -9.0) -> Array:
    """A hand-made reference driver (not learned, for comparison), from the learners' observation
    :func:`observe`: accelerate at ``accel`` unless a surrounding vehicle will be within
    ``conflict`` m of the crossing point while the ego is within that distance of the vehicle's
    lane (both at their current speeds, ± ``gap`` s), or a stopped vehicle stands there; then stop
    before ``stop_x`` (or at once, past it)."""
    if not 0 < accel <= sc.tau_max or not gap >= 0 or not stop_x < LANE_X:
        raise ValueError(f"need 0 < accel ≤ τ_max, gap ≥ 0 and stop_x < {LANE_X}; got {accel}, {gap}, {stop_x}")
    if jnp.shape(obs) != (4 * (sc.n_others + 1),):
        raise ValueError(f"obs must be one observation of shape ({4 * (sc.n_others + 1)},), got {jnp.shape(obs)}")
    o = obs.reshape(-1, 4)
    x, v_ego = o[0, 0], o[0, 2]
    p = o[1:, :2] + o[0, :2]  # the others' positions, from their relative ones
    north = p[:, 0] > 0  # the northbound lane is x = +LANE_X (a stopped car has no heading to read)
    sign = jnp.where(north, 1.0, -1.0)
    ahead, speed = -sign * p[:, 1], sign * o[1:, 3]
    lane = jnp.where(north, LANE_X, -LANE_X)
    conflict = sc.safe_distance + 1.5
    vx = jnp.maximum(v_ego, 0.5)
    ego_in, ego_out = (lane - conflict - x) / vx, (lane + conflict - x) / vx
    moving = speed > 0.3
    other_in = (ahead - conflict) / jnp.where(moving, speed, 1.0)
    other_out = (ahead + conflict) / jnp.where(moving, speed, 1.0)
    clear = (ahead < -conflict) | (x > lane + conflict)
    meets = moving & (other_in < ego_out + gap) & (other_out > ego_in - gap)
    blocks = ~moving & (jnp.abs(ahead) < conflict)
    wait = jnp.any(~clear & (meets | blocks))
    brake = jnp.where(x < stop_x, -(jnp.maximum(v_ego, 0.0) ** 2) / (2 * jnp.maximum(stop_x - x, 0.5)), -sc.tau_max)
    return jnp.stack([jnp.where(wait, jnp.maximum(brake, -sc.tau_max), accel), jnp.zeros(())])


def observe(sc: Scenario, s: Traffic) -> Array:
    """``4 (N + 1)``: the ego's (x, y, v_x, v_y), then each other's position relative to the ego
    and its velocity, with ``obs_noise`` on every entry."""
    ego = jnp.concatenate([s.p[0], s.v[0]])
    others = jnp.concatenate([s.p[1:] - s.p[0], s.v[1:]], axis=1)
    raw = jnp.concatenate([ego[None], others])
    return (raw + sc.obs_noise * s.noise).reshape(-1)


def task(sc: Scenario = Scenario()) -> SafeTask:
    """The intersection as the PO algorithms see it (NER: 0 for an ego that stands still, 1 for
    the return of crossing at 10 m/s from x = −25 m: progress 4.5 plus the bonus)."""
    return SafeTask(
        name="Intersection",
        obs_dim=4 * (sc.n_others + 1),
        horizon=sc.horizon,
        actions=Box((-sc.tau_max, -sc.tau_max), (sc.tau_max, sc.tau_max)),
        r_low=0.0,
        r_high=9.5,
        reset=lambda key: reset(sc, key),
        observe=lambda s: observe(sc, s),
        step=lambda s, u, t: step(sc, s, u, t),
        rows=lambda s, u_nom: rows(sc, s, u_nom),
        render=lambda s: draw(sc, s),
    )


def draw(sc: Scenario, s: Traffic, size: int = 360) -> np.ndarray:
    """A ``(size, size, 3)`` uint8 frame of the scene: the roads, the ego (blue) and the others
    (red) as discs of half the safe distance, the ego's safe distance dashed."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    fig = Figure(figsize=(size / 100, size / 100), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    for y in (-3.5, 3.5):
        ax.axhline(y, color="0.6", lw=0.8)
        ax.axvline(y, color="0.6", lw=0.8)
    p = np.asarray(s.p)
    ax.add_patch(Circle(p[0], sc.safe_distance, fill=False, color="tab:blue", ls="--"))
    for i, xy in enumerate(p):
        ax.add_patch(Circle(xy, sc.safe_distance / 2, color="tab:blue" if i == 0 else "tab:red"))
    ax.set_xlim(-30, 30)
    ax.set_ylim(-30, 30)
    ax.set_aspect("equal")
    ax.axis("off")
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


class Indices(NamedTuple):
    """The case study's indices of one episode (Table 4)."""

    success: Array
    collision: Array
    pass_time: Array
    """Seconds to success (NaN otherwise)."""
    acceleration: Array
    """Mean ‖u‖ of the executed inputs (m/s²)."""
    jerk: Array
    """Mean |ϕ| of the executed inputs (rad), ϕ = u's direction folded into [−π/2, π/2]."""
    infeasible: Array
    """Steps whose QP (43) was infeasible (the least-violation input was executed)."""
    corrections: Array
    min_distance: Array


def heading_angle(u: Array) -> Array:
    """ϕ of ``u = τ (cos ϕ, sin ϕ)`` with τ of either sign: the direction folded into [−π/2, π/2]."""
    return jnp.arctan(u[..., 1] / jnp.where(jnp.abs(u[..., 0]) < 1e-9, 1e-9, u[..., 0]))


class IntersectionEnv(gym.Env):
    """The intersection behind the Gymnasium API: observations ``4 (N + 1)`` float32, actions the
    ego's acceleration in ``[−τ_max, τ_max]²``. ``info`` carries ``cost`` (1.0 on a collision),
    ``min_distance``, and :meth:`safety_rows` gives QP (43)'s rows at the current state for
    :class:`cbfrl.wrappers.SafetyFilter`."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, scenario: Scenario = Scenario()):
        if not isinstance(scenario, Scenario):
            raise TypeError(f"scenario must be a Scenario, got {type(scenario).__name__}")
        self.scenario = sc = scenario
        self.action_space = gym.spaces.Box(-np.float32(sc.tau_max), np.float32(sc.tau_max), (2,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (4 * (sc.n_others + 1),), np.float32)
        self._reset = jax.jit(lambda k: reset(sc, k))
        self._step = jax.jit(lambda s, u: step(sc, s, u))
        self._observe = jax.jit(lambda s: observe(sc, s))
        self._rows = jax.jit(lambda s, u: rows(sc, s, u))
        self._state: Traffic | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._state = self._reset(jax.random.key(int(self.np_random.integers(2**31))))
        return np.asarray(self._observe(self._state), np.float32), {"cost": 0.0}

    def safety_state(self) -> Traffic:
        if self._state is None:
            raise RuntimeError("call reset() first")
        return self._state

    def safety_rows(self, state: Traffic, u_hat: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """QP (43)'s rows at ``state``, the crossing rows linearised at the proposal ``u_hat``
        (zero when None)."""
        u = np.zeros(2, np.float32) if u_hat is None else np.asarray(u_hat, np.float32)
        A, b = self._rows(state, jnp.asarray(u))
        return np.asarray(A, np.float64), np.asarray(b, np.float64)

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() first")
        u = np.asarray(action, np.float32)
        if u.shape != (2,) or not np.all(np.isfinite(u)):
            raise ValueError(f"action must be a finite (2,) acceleration, got {action!r}")
        out = self._step(self._state, jnp.asarray(u))
        self._state = out.state
        terminated = bool(out.violated) or bool(out.terminated)
        truncated = int(out.state.t) >= self.scenario.horizon and not terminated
        info = {
            "cost": float(out.cost),
            "success": bool(out.terminated),
            "min_distance": float(distances(out.state).min()),
        }
        return np.asarray(self._observe(out.state), np.float32), float(out.reward), terminated, truncated, info
