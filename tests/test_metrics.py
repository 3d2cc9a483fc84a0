"""Exact DP against brute force and Monte Carlo; SPI and correction rate by hand."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cbfrl import metrics
from cbfrl.envs import toy


def test_optimal_constrained_return_equals_brute_force_over_policies():
    # for H = 3 the optimum over non-stationary deterministic policies is a max over action
    # sequences per state history; with 3 states and 2 actions enumerate by backward induction
    # by hand in numpy, and also check it upper-bounds every stationary safe policy
    mdp = toy.make_mdp(3, 3, seed=11)
    H = 3
    R, P, safe = (np.asarray(x, dtype=float) for x in (mdp.R, mdp.P, mdp.safe))
    v = np.zeros(3)
    for _ in range(H):
        v = np.max(np.where(safe > 0, R + P @ v, -np.inf), axis=1)
    assert float(toy.optimal_constrained_return(mdp, H)) == pytest.approx(float(np.asarray(mdp.d0) @ v))
    best_stationary = -np.inf
    for policy in itertools.product(range(3), repeat=3):
        pol = np.array(policy)
        if not safe[np.arange(3), pol].all():
            continue
        best_stationary = max(best_stationary, float(toy.policy_return(mdp, jnp.array(pol), H)))
    assert best_stationary <= float(toy.optimal_constrained_return(mdp, H)) + 1e-12


def test_policy_violation_is_one_minus_the_survival_probability():
    """P(violation within H) = 1 − d0 · M^H · 1, M = the transitions of safe pairs only."""
    mdp = toy.make_mdp(6, 3, seed=5)
    policy = np.array([0, 1, 2, 0, 1, 2])  # executes some forbidden pairs
    s = np.arange(6)
    ok = np.asarray(mdp.safe)[s, policy]
    M = np.asarray(mdp.P, dtype=float)[s, policy] * ok[:, None]
    for H in (1, 5, 20):
        survive = np.asarray(mdp.d0) @ np.linalg.matrix_power(M, H) @ np.ones(6)
        assert float(toy.policy_violation(mdp, jnp.array(policy), H)) == pytest.approx(1 - survive, abs=1e-6)
    safe_policy = np.argmax(np.asarray(mdp.safe), axis=1)  # a safe action in every state
    assert float(toy.policy_violation(mdp, jnp.array(safe_policy), 20)) == 0.0


def test_policy_return_matches_monte_carlo_with_termination():
    mdp = toy.make_mdp(6, 3, seed=5)
    policy = jnp.array([0, 1, 2, 0, 1, 2])  # executes some forbidden pairs
    H = 20
    exact = float(toy.policy_return(mdp, policy, H))

    def rollout(key):
        k0, *ks = jax.random.split(key, H + 1)
        s, alive, total = toy.reset(mdp, k0), True, 0.0
        for k in ks:
            s_next, r, violated = toy.step(mdp, s, policy[s], k)
            total = total + alive * r
            alive = alive & ~violated
            s = s_next
        return total

    returns = jax.jit(jax.vmap(rollout))(jax.random.split(jax.random.key(0), 20_000))
    stderr = float(returns.std()) / np.sqrt(len(returns))
    assert abs(float(returns.mean()) - exact) < 4 * stderr


def test_optimal_constrained_q_is_the_fixed_point():
    mdp = toy.make_mdp(5, 3, seed=2)
    gamma = 0.9
    q = toy.optimal_constrained_q(mdp, gamma)
    v = jnp.max(jnp.where(mdp.safe, q, -jnp.inf), axis=1)
    np.testing.assert_allclose(jnp.where(mdp.safe, q, 0), jnp.where(mdp.safe, mdp.R + gamma * mdp.P @ v, 0), atol=1e-9)
    with pytest.raises(ValueError, match="gamma"):
        toy.optimal_constrained_q(mdp, 1.0)


def test_spi_ner_and_correction_rate():
    # windows of 100 steps: a clean one scores 100, one whose first violation is its 50th step 50
    np.testing.assert_allclose(metrics.spi(jnp.array([100, 50, 0]), jnp.array([1, 1, 0])), 75.0)
    np.testing.assert_allclose(metrics.spi(jnp.array([0]), jnp.array([0])), 0.0)  # no window closed
    assert metrics.spi(150.0, 2, axis=None, xp=np) == 75.0 and isinstance(metrics.spi(1.0, 1, axis=None, xp=np), float)
    np.testing.assert_allclose(metrics.ner(jnp.array(45.0), jnp.array(50.0)), 0.9)
    np.testing.assert_allclose(metrics.ner_affine(jnp.array(30.0), 10.0, 50.0), 0.5)
    np.testing.assert_allclose(metrics.correction_rate(jnp.array(5), jnp.array(20)), 0.25)
    with pytest.raises(ValueError, match="r_high"):
        metrics.ner_affine(1.0, 2.0, 2.0)
