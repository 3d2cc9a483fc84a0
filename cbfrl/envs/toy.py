"""Random finite MDPs with forbidden state-action pairs (§5.1): a pure JAX step and a Gymnasium env.

An MDP is drawn from a seed: transitions ``P[s, a] ~ Dirichlet(concentration)`` over next states,
rewards ``R[s, a] ~ U(0, 1)``, an initial distribution ``d0`` uniform over states, and a set of
forbidden pairs, each pair forbidden with probability ``forbid_prob`` while every state keeps at
least one allowed action. Executing a forbidden pair is a violation: it pays its reward, costs 1
and ends the episode; otherwise episodes last ``horizon`` steps (100 in the paper).
"""

from __future__ import annotations

from typing import Any, ClassVar, NamedTuple

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from cbfrl.envs.base import Discrete, SafeTask, Step

Array = jax.Array

HORIZON = 100
PAPER_SIZES = ((10, 5), (20, 10), (50, 20))
"""(|S|, |A|) of MDP-1, MDP-2 and MDP-3."""


class ToyMDP(NamedTuple):
    """A finite MDP (a pytree of arrays, so it can be passed into ``jit``)."""

    P: Array
    """(S, A, S) transition probabilities P(s' | s, a)."""
    R: Array
    """(S, A) expected reward r(s, a)."""
    forbidden: Array
    """(S, A) bool: executing the pair violates the constraint."""
    d0: Array
    """(S,) initial state distribution."""

    @property
    def n_states(self) -> int:
        return self.R.shape[0]

    @property
    def n_actions(self) -> int:
        return self.R.shape[1]

    @property
    def safe(self) -> Array:
        """(S, A) bool, the safe action sets A_s(s)."""
        return ~self.forbidden


def make_mdp(
    n_states: int, n_actions: int, seed: int, *, forbid_prob: float = 0.3, concentration: float = 0.3
) -> ToyMDP:
    """Draw a random MDP with forbidden pairs; the same arguments give the same MDP.

    Args:
      n_states, n_actions: sizes (≥ 1 and ≥ 2).
      seed: integer seed.
      forbid_prob: probability in [0, 1) that a pair is forbidden (each state keeps ≥ 1 safe action).
      concentration: Dirichlet concentration of each next-state distribution (small: sparse).
    """
    if n_states < 1 or n_actions < 2:
        raise ValueError(f"need n_states ≥ 1 and n_actions ≥ 2, got {n_states}, {n_actions}")
    if not 0 <= forbid_prob < 1:
        raise ValueError(f"forbid_prob must be in [0, 1), got {forbid_prob}")
    if not concentration > 0:
        raise ValueError(f"concentration must be > 0, got {concentration}")
    rng = np.random.default_rng(seed)
    P = rng.dirichlet(np.full(n_states, concentration), size=(n_states, n_actions))
    R = rng.uniform(0.0, 1.0, size=(n_states, n_actions))
    forbidden = rng.uniform(size=(n_states, n_actions)) < forbid_prob
    keep = rng.integers(n_actions, size=n_states)  # one action per state stays safe
    forbidden[np.arange(n_states), keep] = False
    d0 = np.full(n_states, 1.0 / n_states)
    # device_put, not jnp.asarray: the same arrays (float32 without x64) without compiling an
    # identity program per shape
    return ToyMDP(*map(jax.device_put, (P, R, forbidden, d0)))


def paper_mdp(index: int, seed: int = 0) -> ToyMDP:
    """MDP-1, -2 or -3 of Table 1 (index 1, 2, 3) drawn from ``seed``."""
    if index not in (1, 2, 3):
        raise ValueError(f"index must be 1, 2 or 3, got {index}")
    n_states, n_actions = PAPER_SIZES[index - 1]
    return make_mdp(n_states, n_actions, seed=1000 * index + seed)


def sample(p: Array, u: Array) -> Array:
    """Index drawn from probabilities ``p: (..., n)`` by inverse CDF with ``u ~ U[0, 1)``: ``(...)``.

    One uniform per draw keeps a jitted training loop to one random-bits call per episode.
    """
    cdf = jnp.cumsum(p, axis=-1)
    return jnp.minimum(jnp.sum(cdf <= u[..., None] * cdf[..., -1:], axis=-1), p.shape[-1] - 1)


def reset(mdp: ToyMDP, key: Array) -> Array:
    """Initial state ``s_0 ~ d0``."""
    return sample(mdp.d0, jax.random.uniform(key, dtype=mdp.d0.dtype))


def step_uniform(mdp: ToyMDP, s: Array, a: Array, u: Array) -> tuple[Array, Array, Array]:
    """One transition ``(s', r, violated)``, ``s' ~ P[s, a]`` drawn with the uniform ``u``."""
    return sample(mdp.P[s, a], u), mdp.R[s, a], mdp.forbidden[s, a]


def step(mdp: ToyMDP, s: Array, a: Array, key: Array) -> tuple[Array, Array, Array]:
    """One transition: ``(s', r, violated)`` with ``s' ~ P[s, a]``, ``r = R[s, a]``."""
    return step_uniform(mdp, s, a, jax.random.uniform(key, dtype=mdp.P.dtype))


class ToyState(NamedTuple):
    """A toy MDP's state as a :class:`~cbfrl.envs.base.SafeTask` carries it."""

    s: Array
    key: Array
    """The stream the next transition is drawn from, as raw key data (``jax.random.key_data``):
    a state holds plain arrays, which checkpoints save."""


# ----------------------------------------------------------------------------------------------
# exact dynamic programming: the optimum NER divides by, and a greedy policy's return and violation


def optimal_constrained_return(mdp: ToyMDP, horizon: int) -> Array:
    """``max_π E[Σ_{t<H} r_t]`` over policies that never execute a forbidden pair, from ``d0``.

    Backward induction: ``V_H = 0``, ``V_t(s) = max_{a ∈ A_s(s)} R(s, a) + P(s, a)·V_{t+1}``.
    """

    def backup(v, _):
        q = mdp.R + mdp.P @ v
        return jnp.max(jnp.where(mdp.safe, q, -jnp.inf), axis=1), None

    v, _ = lax.scan(backup, jnp.zeros(mdp.n_states, mdp.R.dtype), None, length=horizon)
    return mdp.d0 @ v


def policy_return(mdp: ToyMDP, policy: Array, horizon: int) -> Array:
    """Expected ``H``-step return of a deterministic policy ``(S,) int``, episodes ending on a
    violation (whose reward is still paid): ``V_t(s) = R(s, π s) + 1[safe] P(s, π s)·V_{t+1}``."""
    s = jnp.arange(mdp.n_states)
    r, p, ok = mdp.R[s, policy], mdp.P[s, policy], mdp.safe[s, policy]

    def backup(v, _):
        return r + jnp.where(ok, p @ v, 0.0), None

    v, _ = lax.scan(backup, jnp.zeros(mdp.n_states, mdp.R.dtype), None, length=horizon)
    return mdp.d0 @ v


def policy_violation(mdp: ToyMDP, policy: Array, horizon: int) -> Array:
    """Probability that a deterministic policy ``(S,) int`` violates within ``H`` steps:
    ``V_t(s) = 1[forbidden] + 1[safe] P(s, π s)·V_{t+1}``."""
    s = jnp.arange(mdp.n_states)
    p, ok = mdp.P[s, policy], mdp.safe[s, policy]

    def backup(v, _):
        return jnp.where(ok, p @ v, 1.0), None

    v, _ = lax.scan(backup, jnp.zeros(mdp.n_states, mdp.R.dtype), None, length=horizon)
    return mdp.d0 @ v


def optimal_constrained_q(mdp: ToyMDP, gamma: float, tol: float = 1e-10, max_iter: int = 100_000) -> Array:
    """Discounted ``Q*`` of the constrained MDP (only safe actions), by value iteration to ``tol``.

    ``Q(s, a) = R(s, a) + γ P(s, a)·max_{a' ∈ A_s(s')} Q(s', a')``; forbidden pairs get the value
    of executing them once (the episode ends): ``Q(s, a) = R(s, a)`` there.
    """
    if not 0 <= gamma < 1:
        raise ValueError(f"gamma must be in [0, 1), got {gamma}")

    def backup(q):
        v = jnp.max(jnp.where(mdp.safe, q, -jnp.inf), axis=1)
        return jnp.where(mdp.safe, mdp.R + gamma * (mdp.P @ v), mdp.R)

    def cond(c):
        q, q_prev, i = c
        return (jnp.max(jnp.abs(q - q_prev)) > tol) & (i < max_iter)

    q0 = jnp.zeros_like(mdp.R)
    q, _, _ = lax.while_loop(cond, lambda c: (backup(c[0]), c[0], c[2] + 1), (backup(q0), q0, 1))
    return q


def task(mdp: ToyMDP, horizon: int = HORIZON, name: str = "toy") -> SafeTask:
    """The MDP as a :class:`~cbfrl.envs.base.SafeTask` with discrete actions, for the algorithms
    that do not need its tables (tabular Q-learning reads ``P``, ``R`` and ``forbidden`` itself):
    observations one-hot, the violation +1 on a forbidden pair and −1 otherwise, NER's 1 the
    optimal constrained return (:func:`optimal_constrained_return`)."""

    if not isinstance(mdp, ToyMDP):
        raise TypeError(f"mdp must be a ToyMDP, got {type(mdp).__name__}")
    if horizon < 1:
        raise ValueError(f"horizon must be ≥ 1, got {horizon}")

    def reset_(key):
        k_s, k_next = jax.random.split(key)
        return ToyState(reset(mdp, k_s), jax.random.key_data(k_next))

    def step_(state, a, t):
        k_s, k_next = jax.random.split(jax.random.wrap_key_data(state.key))
        s_next, r, violated = step(mdp, state.s, a, k_s)
        next_state = ToyState(s_next, jax.random.key_data(k_next))
        return Step(next_state, r, jnp.zeros((), bool), violated, violated.astype(mdp.R.dtype))

    return SafeTask(
        name=name,
        obs_dim=mdp.n_states,
        horizon=horizon,
        actions=Discrete(mdp.n_actions),
        r_low=0.0,
        r_high=float(optimal_constrained_return(mdp, horizon)),
        reset=reset_,
        observe=lambda state: jax.nn.one_hot(state.s, mdp.n_states, dtype=mdp.R.dtype),
        step=step_,
        violation=lambda state: jnp.where(mdp.forbidden[state.s], 1.0, -1.0),
    )


class ToyMDPEnv(gym.Env):
    """The same MDP behind the Gymnasium API.

    Observations and actions are ``Discrete``; ``info`` carries ``cost`` (1.0 on a violation),
    ``violation`` (bool) and ``safe_actions`` (the safe mask of the new state), so a safety filter
    or a safe agent can use it. A violation sets ``terminated``; the horizon sets ``truncated``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, mdp: ToyMDP | None = None, *, index: int = 1, seed: int = 0, horizon: int = HORIZON):
        if horizon < 1:
            raise ValueError(f"horizon must be ≥ 1, got {horizon}")
        self.mdp = paper_mdp(index, seed) if mdp is None else mdp
        self._P = np.asarray(self.mdp.P)
        self._R = np.asarray(self.mdp.R)
        self._forbidden = np.asarray(self.mdp.forbidden)
        self._d0 = np.asarray(self.mdp.d0)
        self.horizon = horizon
        self.observation_space = gym.spaces.Discrete(self.mdp.n_states)
        self.action_space = gym.spaces.Discrete(self.mdp.n_actions)
        self._s = 0
        self._t = 0

    def _info(self, cost: float = 0.0) -> dict[str, Any]:
        return {"cost": cost, "violation": cost > 0, "safe_actions": ~self._forbidden[self._s]}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._s = int(self.np_random.choice(len(self._d0), p=self._d0))
        self._t = 0
        return self._s, self._info()

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an int in [0, {self.action_space.n}), got {action!r}")
        a = int(action)
        s = self._s
        violated = bool(self._forbidden[s, a])
        reward = float(self._R[s, a])
        self._s = int(self.np_random.choice(len(self._d0), p=self._P[s, a]))
        self._t += 1
        return self._s, reward, violated, self._t >= self.horizon and not violated, self._info(float(violated))
