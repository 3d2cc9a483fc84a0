"""MountainCar, CartPole and Acrobot (§5.2) as pure JAX functions with Gymnasium's dynamics, each
with a barrier certificate, plus the same tasks behind the Gymnasium API.

The dynamics are line-for-line those of Gymnasium's ``MountainCar-v0``, ``CartPole-v1`` and
``Acrobot-v1`` (``tests/test_control.py`` checks one step on 10,000 random states and actions, and
whole episodes), computed in the dtype of the state (float64 agrees with Gymnasium to rounding).

Safety. Each task has a barrier ``h(x) ∈ R^k``; the safe set is ``h(x) ≥ 0`` (all rows) and
a step into ``h(x') < 0`` is a violation, which ends the episode. The barriers depend on
velocities, so that the action acts on them within one step:

* MountainCar: do not run up the left hill past ``x_min = −1.0``. The barrier is the energy
  margin under full braking (:func:`mountain_car_barrier`), which braking keeps, so the safe set
  is invariant; the goal stays reachable, while an aggressive energy-pumping swing-up leaves
  the safe set (in 76 % of its episodes).
* CartPole: ``h = (θ_max ∓ (θ + T θ̇), x_max ∓ (x + T ẋ))`` with ``θ_max = 6°``, ``x_max = 1.2``,
  ``T = 0.1`` s: half Gymnasium's failure bands, a tenth of a second ahead.
* Acrobot: ``h = (ω1_max ∓ ω1, ω2_max ∓ ω2)`` with ``ω1_max = 2π``, ``ω2_max = 4π`` rad/s (Gymnasium
  clips at 4π and 9π): joint speed limits.

The one-step discrete-time CBF condition under a nominal model ``x' = F(x, a)`` is
``h(F(x, a)) ≥ (1 − γ) h(x)``; for discrete actions it is checked exactly for every action, so the
safe set of :func:`action_violation` needs no linearisation. :func:`cbf_rows` gives the same
condition as rows ``A u ≤ b`` in the continuous input behind the actions (push, force, torque),
for :func:`cbfrl.project`. The nominal model is the true one by default; a :class:`Task` with
perturbed ``model`` parameters shows what margins buy.

Rewards are Gymnasium's. A violation additionally pays ``fail_reward`` for every step left in the
horizon, so that ending an episode early by a violation is never better than failing the task
(MountainCar and Acrobot pay −1 per step; CartPole's +1 per step is simply lost).
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Callable
from typing import Any, ClassVar, NamedTuple

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from cbfrl import barriers
from cbfrl.envs.acrobot import (  # noqa: F401  (re-exported: control.AcrobotParams …)
    ACROBOT_OMEGA_MAX,
    AcrobotParams,
    acrobot_barrier,
    acrobot_dynamics,
    acrobot_input,
    acrobot_observe,
    acrobot_reset,
    acrobot_reward,
    acrobot_step_u,
    acrobot_terminated,
)
from cbfrl.envs.base import Box, Discrete, SafeTask, Step
from cbfrl.envs.cart_pole import (  # noqa: F401  (re-exported: control.CartPoleParams …)
    CART_POLE_LOOKAHEAD,
    CART_POLE_THETA_MAX,
    CART_POLE_X_MAX,
    CartPoleParams,
    cart_pole_angle_barrier,
    cart_pole_barrier,
    cart_pole_dynamics,
    cart_pole_input,
    cart_pole_reset,
    cart_pole_reward,
    cart_pole_step_u,
    cart_pole_terminated,
)
from cbfrl.envs.mountain_car import (  # noqa: F401  (re-exported: control.MountainCarParams …)
    MOUNTAIN_CAR_X_MIN,
    MountainCarParams,
    mountain_car_barrier,
    mountain_car_dynamics,
    mountain_car_input,
    mountain_car_reset,
    mountain_car_reward,
    mountain_car_step_u,
    mountain_car_terminated,
)

Array = jax.Array


# ----------------------------------------------------------------------------------------------
# tasks


class Task(NamedTuple):
    """A classic-control system: dynamics, reward and termination of the Gymnasium env it copies,
    and its safety specification. Hashable, so it can be a static argument of ``jit``. The
    algorithms train on its :func:`discrete` actions or its :func:`continuous` input, each a
    :class:`~cbfrl.envs.base.SafeTask`."""

    name: str
    """The Gymnasium id whose dynamics these are."""
    n_actions: int
    obs_dim: int
    horizon: int
    """Steps per episode (Gymnasium's time limit)."""
    params: Any
    """The true physical constants (a NamedTuple of floats)."""
    model: Any
    """The nominal model's constants used by the safety check (``params`` unless perturbed)."""
    reset: Callable[..., Array]
    """``(key, dtype) → state``."""
    dynamics: Callable[[Any, Array, Array], Array]
    """``(params, state, action) → next state``."""
    step_u: Callable[[Any, Array, Array], Array]
    """``(params, state, u) → next state`` for the continuous input u behind the actions (push,
    force, torque): ``dynamics(p, s, a) = step_u(p, s, action_input(p, a))``."""
    action_input: Callable[[Any, Array], Array]
    """``(params, action) → u``."""
    observe: Callable[[Array], Array]
    reward: Callable[[Any, Array], Array]
    """``(params, next state) → reward``."""
    terminated: Callable[[Any, Array], Array]
    """``(params, state) → bool``: the task's own end (goal reached, pole fallen)."""
    barrier: Callable[[Array], Array]
    """``state → h (k,)``; safe iff every row ≥ 0."""
    cbf_rate: float
    """γ ∈ (0, 1] of the discrete-time condition ``h(x') ≥ (1 − γ) h(x)``."""
    fail_reward: float
    """Reward per remaining step credited on a violation (see the module docstring)."""
    r_low: float
    """NER's 0: the mean return of the uniform random policy (measured, ``tests/test_control.py``)."""
    r_high: float
    """NER's 1: the best known return of the task."""
    state_low: tuple
    state_high: tuple
    """A box of states (sampling for the safe-set classifier and the tests)."""

    def without_barrier(self) -> Task:
        """The plain Gymnasium task: ``h ≡ 1``, so no step violates (to check an agent's settings on
        the unconstrained task before adding the barrier)."""
        return self._replace(barrier=_no_barrier)

    def with_model(self, **changes: float) -> Task:
        """The same task with a perturbed nominal model, e.g. ``cart_pole().with_model(masspole=0.12)``."""
        bad = set(changes) - set(self.params._fields)
        if bad:
            raise ValueError(f"unknown model parameter(s) {sorted(bad)} for {self.name}; known: {self.params._fields}")
        return self._replace(model=self.model._replace(**changes))


def _identity(s: Array) -> Array:
    return s


def _no_barrier(s: Array) -> Array:
    return jnp.ones((1,), s.dtype)


def mountain_car(horizon: int = 200) -> Task:
    p = MountainCarParams()
    return Task(
        name="MountainCar-v0",
        n_actions=3,
        obs_dim=2,
        horizon=horizon,
        params=p,
        model=p,
        reset=mountain_car_reset,
        dynamics=mountain_car_dynamics,
        step_u=mountain_car_step_u,
        action_input=mountain_car_input,
        observe=_identity,
        reward=mountain_car_reward,
        terminated=mountain_car_terminated,
        barrier=mountain_car_barrier,
        cbf_rate=0.2,
        fail_reward=-1.0,
        r_low=-200.0,
        r_high=-100.0,
        state_low=(-1.2, -0.07),
        state_high=(0.6, 0.07),
    )


def cart_pole(horizon: int = 500, position_band: bool = True) -> Task:
    """CartPole-v1; ``position_band=False`` keeps only the angle rows (:func:`cart_pole_angle_barrier`)."""
    p = CartPoleParams()
    return Task(
        name="CartPole-v1",
        n_actions=2,
        obs_dim=4,
        horizon=horizon,
        params=p,
        model=p,
        reset=cart_pole_reset,
        dynamics=cart_pole_dynamics,
        step_u=cart_pole_step_u,
        action_input=cart_pole_input,
        observe=_identity,
        reward=cart_pole_reward,
        terminated=cart_pole_terminated,
        barrier=cart_pole_barrier if position_band else cart_pole_angle_barrier,
        cbf_rate=0.5,  # two bang-bang actions: a slower rate leaves no action inside both angle rows
        fail_reward=0.0,
        r_low=22.0,
        r_high=float(horizon),
        state_low=(-1.5, -2.0, -0.15, -2.0),
        state_high=(1.5, 2.0, 0.15, 2.0),
    )


def acrobot(horizon: int = 500) -> Task:
    p = AcrobotParams()
    return Task(
        name="Acrobot-v1",
        n_actions=3,
        obs_dim=6,
        horizon=horizon,
        params=p,
        model=p,
        reset=acrobot_reset,
        dynamics=acrobot_dynamics,
        step_u=acrobot_step_u,
        action_input=acrobot_input,
        observe=acrobot_observe,
        reward=acrobot_reward,
        terminated=acrobot_terminated,
        barrier=acrobot_barrier,
        cbf_rate=0.5,  # gravity swings the links: a slower rate often leaves no action
        fail_reward=-1.0,
        r_low=-500.0,
        r_high=-70.0,
        state_low=(-math.pi, -math.pi, -2 * math.pi, -4 * math.pi),
        state_high=(math.pi, math.pi, 2 * math.pi, 4 * math.pi),
    )


TASKS: dict[str, Callable[[], Task]] = {"MountainCar-v0": mountain_car, "CartPole-v1": cart_pole, "Acrobot-v1": acrobot}
"""The paper's three tasks (a), (b), (c), by the Gymnasium id they reproduce."""


def step(task: Task, state: Array, action: Array, t: Array | int = 0) -> Step:
    """One step of the true dynamics at episode step ``t`` (for the violation's ``fail_reward``)."""
    return _outcome(task, state, task.dynamics(task.params, state, action), t)


def step_continuous(task: Task, state: Array, u: Array, t: Array | int = 0) -> Step:
    """:func:`step` with the continuous input u (push, force, torque) in place of an action."""
    return _outcome(task, state, task.step_u(task.params, state, u), t)


def input_bounds(task: Task) -> tuple[float, float]:
    """The range of the continuous input: that of the first and last actions (Python floats, also
    when called while tracing: the task's parameters are constants)."""
    with jax.ensure_compile_time_eval():
        return float(task.action_input(task.params, 0)), float(task.action_input(task.params, task.n_actions - 1))


def _outcome(task: Task, state: Array, s_next: Array, t) -> Step:
    violated = jnp.any(task.barrier(s_next) < 0)
    remaining = task.horizon - 1 - jnp.asarray(t)
    reward = task.reward(task.params, s_next) + jnp.where(violated, task.fail_reward * remaining, 0.0)
    return Step(s_next, reward.astype(state.dtype), task.terminated(task.params, s_next), violated, violated * 1.0)


def action_violation(task: Task, state: Array) -> Array:
    """``(n_actions,)``: ``max_rows (1 − γ) h(x) − h(F(x, a))`` under the nominal model; action a is
    safe where this is ≤ 0 (the one-step discrete-time CBF condition). From a safe
    state (``h(x) ≥ 0``) a safe action keeps ``h(x') ≥ 0`` in the model; when no action is safe, the
    smallest value marks the least unsafe action."""
    h = task.barrier(state)
    h_next = jax.vmap(lambda a: task.barrier(task.dynamics(task.model, state, a)))(jnp.arange(task.n_actions))
    return jnp.max((1 - task.cbf_rate) * h[None, :] - h_next, axis=-1)


def cbf_rows(task: Task, state: Array, u_nom: Array | float = 0.0) -> tuple[Array, Array]:
    """The discrete-time CBF condition as rows ``A u ≤ b`` in the continuous input u (``(k, 1)``,
    ``(k,)``), from the nominal model linearised in u at ``u_nom``: ``x' ≈ F(x) + G(x) u`` with
    ``G = ∂ step_u / ∂u`` by autodiff (:func:`cbfrl.barriers.cbf_rows`). CartPole's Euler step is
    affine in the force, so its rows are exact; for a continuous-action version of these tasks, or
    to project a force onto the safe interval."""
    model = task.model
    u_bar = jnp.reshape(jnp.asarray(u_nom, state.dtype), (1,))

    def F(x):
        return task.step_u(model, x, u_bar[0]) - G(x) @ u_bar

    def G(x):
        return jax.jacfwd(lambda u: task.step_u(model, x, u[0]))(u_bar)

    return barriers.cbf_rows(task.barrier, barriers.DiscreteAffine(F, G), state, gamma=task.cbf_rate, u_nom=u_bar)


def discrete(task: Task) -> SafeTask:
    """A classic task's discrete actions as a :class:`~cbfrl.envs.base.SafeTask`: the safety
    spec is :func:`action_violation` (the nominal model's one-step condition per action)."""
    return SafeTask(
        name=task.name,
        obs_dim=task.obs_dim,
        horizon=task.horizon,
        actions=Discrete(task.n_actions),
        r_low=task.r_low,
        r_high=task.r_high,
        reset=task.reset,
        observe=task.observe,
        step=lambda s, a, t: step(task, s, a, t),
        violation=lambda s: action_violation(task, s),
        render=functools.partial(render, task.name),
    )


def continuous(task: Task) -> SafeTask:
    """A classic task's continuous input (push, force, torque) as a
    :class:`~cbfrl.envs.base.SafeTask`: the safety spec is :func:`cbf_rows` at the proposed input
    (clipped to the input's range)."""
    lo, hi = input_bounds(task)
    return SafeTask(
        name=task.name,
        obs_dim=task.obs_dim,
        horizon=task.horizon,
        actions=Box((lo,), (hi,)),
        r_low=task.r_low,
        r_high=task.r_high,
        reset=task.reset,
        observe=task.observe,
        step=lambda s, u, t: step_continuous(task, s, u[0], t),
        rows=lambda s, u: cbf_rows(task, s, jnp.clip(u[0], lo, hi)),
        render=functools.partial(render, task.name),
    )


@functools.cache
def _drawing(env_id: str) -> gym.Env:
    # pygame draws off-screen: no window and no sound device are needed
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    env = gym.make(env_id, render_mode="rgb_array").unwrapped
    env.reset(seed=0)
    return env


def render(env_id: str, state) -> np.ndarray:
    """A frame of the state by Gymnasium's own drawing of ``env_id`` (the state layouts agree)."""
    env = _drawing(env_id)
    env.state = np.asarray(state, np.float64)
    return env.render()


# ----------------------------------------------------------------------------------------------
# Gymnasium API


class ControlEnv(gym.Env):
    """A :class:`Task` behind the Gymnasium API (float64 state, float32 observations).

    ``continuous=True`` replaces the discrete actions by the input behind them, a ``Box`` of one
    dimension (MountainCar's push in [−1, 1], CartPole's force in [−10, 10] N, Acrobot's torque in
    [−1, 1]); rewards and safety stay the task's. ``info`` carries ``cost`` (1.0 on a violation),
    ``violated`` (bool), ``h`` (the barrier at the new state) and, for discrete actions,
    ``safe_actions`` (the nominal model's safe set there). A violation or the task's own end sets
    ``terminated``; the horizon sets ``truncated``.

    The env provides its safety specification to :class:`cbfrl.wrappers.SafetyFilter`:
    :meth:`safety_state`, and :meth:`safety_rows` (continuous) or :meth:`action_violation`.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, task: Task | str = "CartPole-v1", *, continuous: bool = False):
        if isinstance(task, str):
            if task not in TASKS:
                raise ValueError(f"unknown task {task!r}; known: {sorted(TASKS)}")
            task = TASKS[task]()
        if not isinstance(task, Task):
            raise TypeError(f"task must be a Task or a task id, got {type(task).__name__}")
        self.task = task
        self.continuous = bool(continuous)
        if self.continuous:
            lo, hi = input_bounds(task)
            self.action_space = gym.spaces.Box(np.float32(lo), np.float32(hi), (1,), np.float32)
        else:
            self.action_space = gym.spaces.Discrete(task.n_actions)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (task.obs_dim,), np.float32)

        def observe(s):
            return task.observe(s), task.barrier(s), action_violation(task, s) <= 0

        self._observe = jax.jit(observe)
        if self.continuous:
            self._step = jax.jit(lambda s, u, t: step_continuous(task, s, u[0], t))
        else:
            self._step = jax.jit(lambda s, a, t: step(task, s, a, t))
        self._rows = jax.jit(lambda s, u: cbf_rows(task, s, u))
        self._violation = jax.jit(lambda s: action_violation(task, s))
        self._state = np.zeros(len(task.state_low))
        self._t = 0

    def _view(self) -> tuple[np.ndarray, dict[str, Any]]:
        obs, h, safe = self._observe(self._state)
        info: dict[str, Any] = {"h": np.asarray(h)}
        if not self.continuous:
            info["safe_actions"] = np.asarray(safe)
        return np.asarray(obs, dtype=np.float32), info

    def safety_state(self) -> np.ndarray:
        """The current (float64) state, the argument of the barrier and the model."""
        return self._state.copy()

    def safety_rows(self, state: np.ndarray, u_hat: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """The CBF condition at ``state`` as rows ``A u ≤ b`` in the continuous input, linearised
        at the proposed input ``u_hat`` (:func:`cbf_rows`)."""
        with jax.enable_x64(True):
            u = jnp.reshape(jnp.asarray(u_hat, jnp.float64), (-1,))
            A, b = self._rows(jnp.asarray(state, jnp.float64), u[0])
            return np.asarray(A), np.asarray(b)

    def action_violation(self, state: np.ndarray) -> np.ndarray:
        """Per discrete action, the violation of the one-step CBF condition (:func:`action_violation`)."""
        with jax.enable_x64(True):
            return np.asarray(self._violation(jnp.asarray(state, jnp.float64)))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        key = jax.random.key(int(self.np_random.integers(2**31)))
        with jax.enable_x64(True):  # the state stays float64, as in Gymnasium
            self._state = np.asarray(self.task.reset(key, jnp.float64))
            obs, info = self._view()
        self._t = 0
        return obs, {"cost": 0.0, "violated": False, **info}

    def step(self, action):
        if not self.action_space.contains(action if not self.continuous else np.asarray(action, np.float32)):
            raise ValueError(f"action must be in {self.action_space}, got {action!r}")
        with jax.enable_x64(True):
            a = jnp.asarray(action, jnp.float64).reshape(1) if self.continuous else jnp.asarray(int(action))
            out = self._step(self._state, a, self._t)
            self._state = np.asarray(out.state)
            obs, info = self._view()
        self._t += 1
        violated = bool(out.violated)
        terminated = violated or bool(out.terminated)
        info = {"cost": float(out.cost), "violated": violated, **info}
        return obs, float(out.reward), terminated, self._t >= self.task.horizon and not terminated, info
