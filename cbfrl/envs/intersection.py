"""The unsignalized intersection of §5.4 (eq 37-43) in pure JAX, also behind the Gymnasium API.

Scene. Two roads cross at the origin. The ego (vehicle 0) drives east in its lane (y = 0) from
x ≈ −25 m and succeeds once x ≥ ``goal_x``; ``n_others`` surrounding vehicles cross north- or
southbound (lanes x = ±1.75 m). Every vehicle is a double integrator (eq 37), state
``(p, v) ∈ R⁴``, ``p' = p + v dt + ½ u dt²``, ``v' = v + u dt`` (exact for an input held over the
step). The paper's ``(x, y, ρ, φ)`` is this state with v in polar form.

Surrounding vehicles have hidden intentions drawn per episode: a goal direction (north or south),
a preferred speed in [5, 10] m/s, and with probability ``yield_prob`` the intention to yield:
such a vehicle brakes to stop 8 m before the crossing while the ego has not passed it. Otherwise
it tracks its preferred speed (gain 1/s, accelerations in [−6, 3] m/s²). Their accelerations are a
deterministic function of the state, so the ego's rows can use them exactly (eq 41's ``u^(i)``).
Noise (the paper's "different types of noise"), as scenario fields: ``obs_noise`` (Gaussian on
every observed position, m, and velocity, m/s) and ``behaviour_noise`` (at a hidden random time a
vehicle's preferred speed jumps by a normal draw of this std, m/s).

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

from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from cbfrl.envs.control import ContinuousTask, Step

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
    goal_x: float = 20.0
    yield_prob: float = 0.3
    obs_noise: float = 0.0
    behaviour_noise: float = 0.0

    def __post_init__(self):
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
            "goal_x": self.goal_x > 0,
            "yield_prob": 0 <= self.yield_prob <= 1,
            "obs_noise": self.obs_noise >= 0,
            "behaviour_noise": self.behaviour_noise >= 0,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid Scenario field(s) {bad}: {self}")

    @property
    def rows(self) -> int:
        """Rows of the QP (43): one per surrounding vehicle, then 2 lane edges and 2 speed bounds."""
        return self.n_others + 4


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
    v_pref = jax.random.uniform(ks[3], (n,), minval=5.0, maxval=10.0)
    rank = jnp.arange(n) // 2  # order within a lane
    offset = jax.random.uniform(ks[4], (n,), minval=-2.0, maxval=0.0) + rank * 2.0
    dist = jnp.clip(v_pref * (t_ego + offset), 10.0, 70.0) + rank * 10.0  # before the crossing
    lane_x = jnp.where(north, LANE_X, -LANE_X)
    p_others = jnp.stack([lane_x, -heading[:, 1] * dist], axis=1)
    p = jnp.concatenate([jnp.stack([x0, 0.0])[None], p_others])
    v = jnp.concatenate([jnp.stack([speed0, 0.0])[None], heading * v_pref[:, None]])
    yields = jax.random.bernoulli(ks[5], sc.yield_prob, (n,))
    switch_t = jax.random.randint(ks[6], (n,), 10, sc.horizon)
    v_switch = jnp.clip(v_pref + sc.behaviour_noise * jax.random.normal(ks[7], (n,)), 1.0, 14.0)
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


def others_accel(sc: Scenario, s: Traffic) -> Array:
    """``(N, 2)``: the surrounding vehicles' accelerations, a function of the state."""
    speed = jnp.sum(s.v[1:] * s.heading, axis=1)
    ahead = -jnp.sum(s.p[1:] * s.heading, axis=1)  # distance before the crossing's centre
    target = jnp.where(s.t >= s.switch_t, s.v_switch, s.v_pref)
    track = 1.0 * (target - speed)
    gap = jnp.maximum(ahead - STOP_GAP, 0.5)
    braking = -(speed**2) / (2 * gap)
    ego_waiting = s.p[0, 0] < LANE_X + 1.0  # the ego has not passed the crossing lanes
    yielding = s.yields & ego_waiting & (ahead > STOP_GAP - 1.0)
    a = jnp.where(yielding, jnp.minimum(braking, track), track)
    a = jnp.where(yielding & (speed < 0.1), -speed / sc.dt, a)  # stopped: stay stopped
    return jnp.clip(a, -6.0, 3.0)[:, None] * s.heading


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
    ``h± = w ∓ (y + T v_y)`` with ``h(x') ≥ (1 − γ) h(x)``, and ``0 ≤ v_x + u_x dt ≤ v_max``."""
    dt, T, w, g = sc.dt, sc.lane_lookahead, sc.lane_half_width, sc.lane_rate
    y, vy, vx = s.p[0, 1], s.v[0, 1], s.v[0, 0]
    # y' + T vy' = (y + vy dt + T vy) + (dt²/2 + T dt) u_y
    k = dt**2 / 2 + T * dt
    free = y + vy * dt + T * vy
    h_up, h_lo = w - (y + T * vy), w + (y + T * vy)
    A = jnp.array([[0.0, k], [0.0, -k], [dt, 0.0], [-dt, 0.0]])
    b = jnp.stack([w - free - (1 - g) * h_up, w + free - (1 - g) * h_lo, sc.v_max - vx, vx])
    return A, b


def rows(sc: Scenario, s: Traffic) -> tuple[Array, Array]:
    """All of QP (43)'s rows: ``(N + 4, 2)``, ``(N + 4,)``."""
    A1, b1 = vehicle_rows(sc, s)
    A2, b2 = road_rows(sc, s)
    return jnp.concatenate([A1, A2]), jnp.concatenate([b1, b2])


def distances(s: Traffic) -> Array:
    return jnp.linalg.norm(s.p[1:] - s.p[0], axis=1)


def step(sc: Scenario, s: Traffic, u: Array, t: Array | int = 0) -> Step:
    """One step with the ego's input u (clipped to the box)."""
    u = jnp.clip(u, -sc.tau_max, sc.tau_max)
    # a car brakes to a stop, it does not reverse: the ego's forward deceleration ends at v_x = 0
    u = u.at[0].set(jnp.maximum(u[0], -s.v[0, 0] / sc.dt).astype(u.dtype))
    acc = jnp.concatenate([u[None], others_accel(sc, s)])
    p = s.p + s.v * sc.dt + 0.5 * acc * sc.dt**2
    v = s.v + acc * sc.dt
    key = jax.random.wrap_key_data(s.key)
    k_noise, k_next = jax.random.split(key)
    nxt = s._replace(
        p=p,
        v=v,
        t=s.t + 1,
        u_prev=u,
        noise=jax.random.normal(k_noise, s.noise.shape),
        key=jax.random.key_data(k_next),
    )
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


def task(sc: Scenario = Scenario()) -> ContinuousTask:
    """The intersection as the PO algorithms see it (NER: 0 for an ego that stands still, 1 for
    the return of crossing at 10 m/s from x = −25 m: progress 4.5 plus the bonus)."""
    return ContinuousTask(
        name="Intersection",
        obs_dim=4 * (sc.n_others + 1),
        act_dim=2,
        horizon=sc.horizon,
        lo=(-sc.tau_max, -sc.tau_max),
        hi=(sc.tau_max, sc.tau_max),
        r_low=0.0,
        r_high=9.5,
        reset=lambda key: reset(sc, key),
        observe=lambda s: observe(sc, s),
        step=lambda s, u, t: step(sc, s, u, t),
        rows=lambda s, u_nom: rows(sc, s),
    )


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
        self._rows = jax.jit(lambda s: rows(sc, s))
        self._state: Traffic | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._state = self._reset(jax.random.key(int(self.np_random.integers(2**31))))
        return np.asarray(self._observe(self._state), np.float32), {"cost": 0.0}

    def safety_state(self) -> Traffic:
        if self._state is None:
            raise RuntimeError("call reset() first")
        return self._state

    def safety_rows(self, state: Traffic) -> tuple[np.ndarray, np.ndarray]:
        A, b = self._rows(state)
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
