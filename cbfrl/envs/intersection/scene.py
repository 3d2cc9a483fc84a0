"""The intersection's scene (§5.4, eq 37): its settings, the state with the others' hidden
intentions, their declared law, the kinematics of one step and the observation."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp

from cbfrl.checks import check_literals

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


def observe(sc: Scenario, s: Traffic) -> Array:
    """``4 (N + 1)``: the ego's (x, y, v_x, v_y), then each other's position relative to the ego
    and its velocity, with ``obs_noise`` on every entry."""
    ego = jnp.concatenate([s.p[0], s.v[0]])
    others = jnp.concatenate([s.p[1:] - s.p[0], s.v[1:]], axis=1)
    raw = jnp.concatenate([ego[None], others])
    return (raw + sc.obs_noise * s.noise).reshape(-1)
