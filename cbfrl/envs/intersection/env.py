"""The intersection as a task: the step with its reward and outcomes, the reference driver, the
:class:`~cbfrl.envs.base.SafeTask`, a drawing, the case-study indices and the Gymnasium env."""

from __future__ import annotations

from typing import Any, ClassVar, NamedTuple

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from cbfrl.envs.base import Box, SafeTask, Step
from cbfrl.envs.intersection.rows import rows
from cbfrl.envs.intersection.scene import LANE_X, Scenario, Traffic, advance, distances, executed, observe, reset

Array = jax.Array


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
