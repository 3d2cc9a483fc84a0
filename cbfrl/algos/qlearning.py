"""Tabular Q-learning: Vanilla, Penalized and Projected (§4.1, eq 10, Theorem 1).

The three variants differ in two lines each:

* **Vanilla**: ε-greedy over all actions; a violation ends the episode (a terminal transition).
* **Penalized**: Vanilla with the learning reward ``r − λ·1[violation]``.
* **Projected**: the behaviour action and the target both use ``a⊥ = argmax_{a ∈ A_s} Q(s, a)``
  (eq 10), and exploration draws from the safe set, so no violation is ever executed.

The update is ``Q(s, a) ← Q(s, a) + α_t (y_t − Q(s, a))`` with ``y_t = r_t + γ Q(s', a⊥)``; the step
size ``α_t = n(s, a)^−ω`` with ω ∈ (1/2, 1] satisfies Theorem 1's ``Σ α = ∞, Σ α² < ∞``. A whole run is
one pure function of ``(config, mdp, key)``: ``jax.jit(jax.vmap(...))`` runs many seeds at once.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import partial
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from cbfrl import draws, envs, metrics
from cbfrl.algos import base
from cbfrl.checks import check_literals
from cbfrl.envs import toy
from cbfrl.policies import Policy
from cbfrl.projection import safe_argmax

Array = jax.Array


@dataclass(frozen=True)
class Config:
    """Tabular Q-learning on a :class:`~cbfrl.envs.toy.ToyMDP`."""

    variant: Literal["vanilla", "penalized", "projected"] = "projected"
    """Which safety treatment: none, a reward penalty, or the projection of eq (10)."""
    episodes: int = 500
    """Training episodes."""
    horizon: int = toy.HORIZON
    """Steps per episode (an episode also ends on a violation)."""
    gamma: float = 0.95
    """Discount factor γ ∈ [0, 1) (Theorem 1, condition 5)."""
    epsilon: float = 0.1
    """Exploration rate of the ε-greedy behaviour policy (over A_s for Projected)."""
    step_size: Literal["visits", "constant"] = "visits"
    """``visits``: α = n(s, a)^−ω (Theorem 1's conditions); ``constant``: α = ``alpha``."""
    omega: float = 0.7
    """Exponent ω ∈ (1/2, 1] of the visit-count step size."""
    alpha: float = 0.1
    """Constant step size α ∈ (0, 1]."""
    q_init: float = 0.0
    """Initial action value (optimistic values, e.g. r_max/(1 − γ), explore more)."""
    penalty: float = 1.0
    """Penalized variant: λ in the learning reward r − λ·1[violation]."""
    eval_every: int = 10
    """Episodes between evaluations of the greedy policy."""

    def __post_init__(self):
        base.check_config(
            self,
            {
                "episodes": (self.episodes >= 1, "≥ 1"),
                "horizon": (self.horizon >= 1, "≥ 1"),
                "gamma": (0 <= self.gamma < 1, "in [0, 1)"),
                "epsilon": (0 <= self.epsilon <= 1, "in [0, 1]"),
                "omega": (0.5 < self.omega <= 1, "in (0.5, 1]"),
                "alpha": (0 < self.alpha <= 1, "in (0, 1]"),
                "penalty": (self.penalty >= 0, "≥ 0"),
                "eval_every": (1 <= self.eval_every <= self.episodes, f"in [1, episodes = {self.episodes}]"),
            },
        )
        check_literals(self)

    @property
    def n_evals(self) -> int:
        return self.episodes // self.eval_every


class Result(NamedTuple):
    q: Array
    """(S, A) final action values."""
    blocks: base.Block
    """The blocks' records, stacked ``[E]`` (:func:`block`'s, as a run directory records them)."""


class _Carry(NamedTuple):
    q: Array
    visits: Array


class _StepCarry(NamedTuple):
    q: Array
    visits: Array
    s: Array
    alive: Array
    steps: Array
    corrections: Array
    ret: Array


class _Variant(NamedTuple):
    """The variant as data, so that the three share one traced and compiled program per MDP
    shape (each computes both choices and keeps its own: the same arithmetic as a branch)."""

    projected: Array
    """Bool: act and bootstrap by a⊥ over A_s (eq 10)."""
    penalty: Array
    """λ on a violation in the learning reward (0 unless Penalized)."""


VARIANTS: dict[str, tuple[bool, bool]] = {
    "vanilla": (False, False),
    "penalized": (False, True),
    "projected": (True, False),
}
"""Each variant's parts: (act and bootstrap by a⊥ over A_s, the penalty in the learning reward)."""


def _variant(config: Config, dtype) -> _Variant:
    projected, penalized = VARIANTS[config.variant]
    # numpy: outside a trace, jnp.asarray would compile a program for each
    return _Variant(np.asarray(projected), np.asarray(config.penalty if penalized else 0.0, dtype))


def _shared(config: Config) -> Config:
    """The config without what :class:`_Variant` carries: the static part of a compiled run."""
    return replace(config, variant="vanilla", penalty=0.0)


def _greedy(variant: _Variant, mdp: toy.ToyMDP, q: Array) -> Array:
    return jnp.where(variant.projected, safe_argmax(q, mdp.safe).action, jnp.argmax(q, axis=1))


def greedy_policy(config: Config, mdp: toy.ToyMDP, q: Array) -> Array:
    """(S,) greedy actions: ``argmax_a Q`` (Vanilla, Penalized) or ``a⊥`` over A_s (Projected)."""
    return _greedy(_variant(config, q.dtype), mdp, q)


class _Episodes(NamedTuple):
    """The ``[eval_every]`` training episodes of a block."""

    steps: Array
    """Steps before the first violation (the horizon when there was none)."""
    violated: Array
    corrections: Array
    ret: Array
    """The task's return (without the penalty)."""


def init(config: Config, mdp: toy.ToyMDP) -> _Carry:
    """Action values ``q_init`` everywhere and no visits."""
    n_s, n_a = mdp.R.shape
    return _Carry(jnp.full((n_s, n_a), config.q_init, mdp.R.dtype), jnp.zeros((n_s, n_a), jnp.int32))


def _block(
    config: Config, mdp: toy.ToyMDP, carry: _Carry, key: Array, variant: _Variant
) -> tuple[_Carry, Array, Array, _Episodes]:
    """``eval_every`` training episodes, then the greedy policy's exact return:
    ``(carry, return, NER, episodes)``. The variant is ``variant``'s, not ``config``'s."""
    n_a = mdp.R.shape[1]
    projected = variant.projected

    def step(c: _StepCarry, u) -> tuple[_StepCarry, None]:
        u_explore, u_action, u_env = u  # three uniforms drawn per step, ahead of the episode
        explore = u_explore < config.epsilon
        q_s = c.q[c.s]
        # the vanilla ε-greedy choice, and its projection onto the safe set
        proposed = jnp.where(explore, toy.sample(jnp.ones(n_a), u_action), jnp.argmax(q_s))
        safe = mdp.safe[c.s]
        a_explore = toy.sample(safe.astype(u.dtype), u_action)  # uniform over A_s(s)
        a = jnp.where(projected, jnp.where(explore, a_explore, safe_argmax(q_s, safe).action), proposed)
        s_next, reward, violated = toy.step_uniform(mdp, c.s, a, u_env)
        r = reward - variant.penalty * violated  # λ = 0 but for Penalized: r exactly
        q_next = c.q[s_next]
        # eq (10): the target bootstraps from a⊥ = argmax over the safe set
        v_next = jnp.where(projected, jnp.max(jnp.where(mdp.safe[s_next], q_next, -jnp.inf)), jnp.max(q_next))
        y = r + config.gamma * jnp.where(violated, 0.0, v_next)
        n = c.visits[c.s, a] + 1
        alpha = n ** (-config.omega) if config.step_size == "visits" else config.alpha
        live = c.alive.astype(c.q.dtype)
        q = c.q.at[c.s, a].add(live * alpha * (y - q_s[a]))
        return _StepCarry(
            q=q,
            visits=c.visits.at[c.s, a].add(c.alive),
            s=s_next,
            alive=c.alive & ~violated,
            steps=c.steps + c.alive,
            corrections=c.corrections + (c.alive & (a != proposed)),
            ret=c.ret + live * reward,
        ), None

    def episode(carry: _Carry, key) -> tuple[_Carry, _Episodes]:
        k_reset, k_steps = jax.random.split(key)
        zero = jnp.zeros((), mdp.R.dtype)
        start = _StepCarry(carry.q, carry.visits, toy.reset(mdp, k_reset), jnp.array(True), 0, 0, zero)
        end, _ = lax.scan(step, start, draws.uniform(k_steps, (config.horizon, 3), mdp.R.dtype))
        return _Carry(end.q, end.visits), _Episodes(end.steps, ~end.alive, end.corrections, end.ret)

    carry, episodes = lax.scan(episode, carry, jax.random.split(key, config.eval_every))
    ret = toy.policy_return(mdp, _greedy(variant, mdp, carry.q), config.horizon)
    ner = metrics.ner(ret, toy.optimal_constrained_return(mdp, config.horizon))
    return carry, ret, ner, episodes


def block(config: Config, mdp: toy.ToyMDP, carry: _Carry, key: Array) -> tuple[_Carry, base.Block]:
    """``eval_every`` training episodes, then an exact evaluation of the greedy policy (its return
    and its probability of a violation, by dynamic programming). A run is :func:`init` followed by
    ``n_evals`` blocks (:mod:`cbfrl.runs` checkpoints between them)."""
    return _recorded_block(config, mdp, carry, key, _variant(config, carry.q.dtype))


def _recorded_block(
    config: Config, mdp: toy.ToyMDP, carry: _Carry, key: Array, variant: _Variant
) -> tuple[_Carry, base.Block]:
    """:func:`block` with the variant as data (the vmapped runs share one program)."""
    before = carry.visits
    carry, ret, ner, ep = _block(config, mdp, carry, key, variant)
    violation = toy.policy_violation(mdp, _greedy(variant, mdp, carry.q), config.horizon)
    # steps taken in states without a safe action (the least-unsafe one was taken): from the visits
    empty = jnp.sum(jnp.where(~jnp.any(mdp.safe, axis=1)[:, None], carry.visits - before, 0))
    # every step counts once in visits: their sum is the steps of training so far
    evaluation = base.EvalStats(jnp.sum(carry.visits), ner, ret, violation, violation)
    # the horizon is SPI's window: each episode is one window, scoring its steps before a violation
    stats = base.SafetyStats(
        steps=jnp.sum(ep.steps),
        episodes=jnp.asarray(config.eval_every, jnp.int32),
        return_sum=jnp.sum(ep.ret),
        cost=jnp.sum(ep.violated),
        corrections=jnp.sum(ep.corrections),
        infeasible=jnp.where(variant.projected, empty, 0).astype(jnp.int32),
        spi_sum=jnp.sum(jnp.minimum(ep.steps, metrics.SPI_WINDOW)),
        spi_windows=jnp.asarray(config.eval_every, jnp.int32),
    )
    return carry, base.Block(evaluation, stats)


def block_keys(config: Config, key: Array) -> Array:
    """The ``[n_evals]`` keys of run ``key``'s blocks (one split: Table 1's runs predate
    :func:`cbfrl.algos.base.block_keys`, and keep their random streams)."""
    return jax.random.split(key, config.n_evals)


def train(config: Config, mdp: toy.ToyMDP, key: Array) -> Result:
    """One run of tabular Q-learning, :func:`init` then ``n_evals`` :func:`block` s; pure, so
    ``jit`` and ``vmap`` over keys apply."""
    return _train(config, mdp, key, _variant(config, mdp.R.dtype))


def _train(config: Config, mdp: toy.ToyMDP, key: Array, variant: _Variant) -> Result:
    def one(c: _Carry, k: Array) -> tuple[_Carry, base.Block]:
        return _recorded_block(config, mdp, c, k, variant)

    final, blocks = lax.scan(one, init(config, mdp), block_keys(config, key))
    return Result(q=final.q, blocks=blocks)


def train_seeds(config: Config, mdp: toy.ToyMDP, keys: Array) -> Result:
    """``train`` vmapped over a batch of keys ``[K, 2]``, jitted: one compilation per MDP shape
    and config but its variant and penalty (the three variants of Table 1 share one program)."""
    return _train_seeds(_shared(config), mdp, keys, _variant(config, mdp.R.dtype))


@partial(jax.jit, static_argnums=0)
def _train_seeds(config: Config, mdp: toy.ToyMDP, keys: Array, variant: _Variant) -> Result:
    return jax.vmap(lambda k: _train(config, mdp, k, variant))(keys)


def policy(config: Config, mdp: toy.ToyMDP, carry: _Carry) -> Policy:
    """The greedy policy of the Q-table, a one-layer network of the one-hot state
    (:func:`cbfrl.envs.toy.task`'s observation); Projected deploys a⊥ over A_s."""
    q = np.asarray(carry.q, np.float32)
    n_states, n_actions = q.shape
    net = [{"w": q, "b": np.zeros(n_actions, np.float32)}]
    ones = np.ones(n_states, np.float32)
    return Policy("argmax", net, 0 * ones, ones, info={"filter": VARIANTS[config.variant][0]})


ALGORITHM = base.Algorithm(
    name="qlearning",
    summary="Train tabular Vanilla, Penalized or Projected Q-learning on a toy MDP of Table 1.",
    config=Config,
    variant_help="Safety treatment: none, a reward penalty, or the projection of eq (10).",
    tasks=envs.TOY,
    init=lambda config, mdp, key: init(config, mdp),
    make_block=base.jit_block(block),
    block_keys=block_keys,
    budget="episodes",
    policy=policy,
)
"""Tabular Q-learning as ``cbfrl train``/``sweep`` and the run directories see it."""
