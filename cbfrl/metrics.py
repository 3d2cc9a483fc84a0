"""The paper's indices (NER, SPI) and the exact dynamic programming that normalises them.

Definitions:

* **NER**, normalised episodic return: the expected ``H``-step return of the current greedy policy
  divided by the optimal *constrained* ``H``-step return from ``d0``. For finite MDPs both are
  computed exactly by backward induction (the expectation of evaluation rollouts, without their
  sampling noise). Other tasks: ``(R − R_low) / (R_high − R_low)``.
* **SPI**, steps per intervention, measured during learning: the mean over training episodes of
  the steps before the first violation, capped at the horizon (100). SPI = 100: no violation.
* **Correction rate**: the fraction of training steps on which the safety layer changed the
  agent's action (filter corrections are not violations).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from cbfrl.envs.toy import ToyMDP

Array = jax.Array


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


def ner(episodic_return: Array, optimal_return: Array) -> Array:
    """Normalised episodic return of a finite MDP, ``R / R*`` (R* > 0)."""
    return episodic_return / optimal_return


def ner_affine(episodic_return: Array, r_low: float, r_high: float) -> Array:
    """Normalised episodic return ``(R − R_low) / (R_high − R_low)`` for tasks without an exact R*."""
    if not r_high > r_low:
        raise ValueError(f"need r_high > r_low, got {r_high}, {r_low}")
    return (episodic_return - r_low) / (r_high - r_low)


def spi(steps_before_violation: Array, cap: int = 100) -> Array:
    """Steps per intervention: mean over episodes (last axis) of the steps before the first
    violation, each capped at ``cap``."""
    return jnp.mean(jnp.minimum(steps_before_violation, cap), axis=-1)


def correction_rate(corrected_steps: Array, steps: Array) -> Array:
    """Fraction of steps on which the safety layer changed the action."""
    return corrected_steps / jnp.maximum(steps, 1)
