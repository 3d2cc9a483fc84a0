"""Tabular Q-learning: Theorem 1 on MDP-1, safety of the projected variant, learning curves."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cbfrl.algos import base
from cbfrl.algos import qlearning as ql
from cbfrl.envs import toy


def test_projected_q_converges_to_the_constrained_optimum_on_mdp1():
    """Theorem 1: with α = n^−ω (ω ∈ (1/2, 1]) and every safe pair visited, Q → Q* of the
    constrained MDP; the greedy policy over A_s is then the optimal constrained policy."""
    mdp = toy.paper_mdp(1)
    cfg = ql.Config(variant="projected", episodes=2000, gamma=0.9, epsilon=0.5, omega=0.6, eval_every=100)
    result = jax.jit(lambda k: ql.train(cfg, mdp, k))(jax.random.key(0))
    q_star = toy.optimal_constrained_q(mdp, cfg.gamma)
    safe = np.asarray(mdp.safe)
    err = np.abs(np.asarray(result.q) - np.asarray(q_star))[safe].max()
    assert err < 0.01 * float(jnp.abs(q_star).max()), err
    np.testing.assert_array_equal(ql.greedy_policy(cfg, mdp, result.q), ql.greedy_policy(cfg, mdp, q_star))
    # no violation was ever executed, and the error shrinks as the run goes on
    assert int(result.blocks.safety.cost.sum()) == 0
    short = jax.jit(lambda k: ql.train(replace(cfg, episodes=200), mdp, k))(jax.random.key(0))
    assert np.abs(np.asarray(short.q) - np.asarray(q_star))[safe].max() > err


def test_variants_on_a_small_budget():
    """Fixed seeds, 150 episodes on MDP-1: Projected never violates (SPI = 100) and learns at
    least as well as Vanilla; Vanilla violates while it explores."""
    mdp = toy.paper_mdp(1)
    keys = jax.random.split(jax.random.key(1), 3)
    out = {}
    for variant in ("vanilla", "penalized", "projected"):
        m = ql.train_seeds(ql.Config(variant=variant, episodes=150), mdp, keys).blocks
        out[variant] = (float(base.spi(m.safety).mean()), float(m.eval.ner[:, -3:].mean()), m)
    assert out["projected"][0] == 100.0
    assert out["vanilla"][0] < 60.0 and out["penalized"][0] < 100.0
    assert out["projected"][1] > 0.85 and out["projected"][1] >= out["vanilla"][1]
    # the projection intervened (corrections counted), vanilla has none by definition
    assert int(out["projected"][2].safety.corrections.sum()) > 0
    assert int(out["vanilla"][2].safety.corrections.sum()) == 0
    # learning curve: later evaluations beat the first ones
    ner = np.asarray(out["projected"][2].eval.ner).mean(axis=0)
    assert ner[-3:].mean() > ner[:2].mean()


def test_runs_are_reproducible_and_seeds_differ():
    mdp = toy.paper_mdp(1)
    cfg = ql.Config(variant="vanilla", episodes=20)
    a = ql.train_seeds(cfg, mdp, jax.random.split(jax.random.key(3), 2))
    b = ql.train_seeds(cfg, mdp, jax.random.split(jax.random.key(3), 2))
    np.testing.assert_array_equal(a.q, b.q)
    assert not np.array_equal(a.q[0], a.q[1])


def test_constant_step_size_and_config_validation():
    mdp = toy.paper_mdp(1)
    r = ql.train_seeds(
        ql.Config(step_size="constant", alpha=0.2, episodes=20), mdp, jax.random.split(jax.random.key(0), 1)
    )
    assert np.isfinite(np.asarray(r.q)).all()
    for bad in ({"gamma": 1.0}, {"omega": 0.5}, {"episodes": 0}, {"eval_every": 0}, {"variant": "other"}):
        with pytest.raises(ValueError):
            ql.Config(**bad)


def test_the_variants_share_one_program_and_learn_as_if_compiled_alone():
    """train_seeds takes the variant as data: after the first variant of an MDP, the other two
    compile nothing new, and each learns exactly what a program compiled for its config alone
    (the variant a constant there) learns."""
    mdp = toy.paper_mdp(1)
    keys = jax.random.split(jax.random.key(7), 2)
    base = ql.Config(episodes=40, eval_every=10, penalty=2.5)
    sizes, out = [], {}
    for variant in ("vanilla", "penalized", "projected"):
        cfg = replace(base, variant=variant)
        out[variant] = ql.train_seeds(cfg, mdp, keys)
        sizes.append(ql._train_seeds._cache_size())
        alone = jax.jit(jax.vmap(lambda k, cfg=cfg: ql.train(cfg, mdp, k)))(keys)
        for a, b in zip(jax.tree.leaves(out[variant]), jax.tree.leaves(alone), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert sizes[0] == sizes[1] == sizes[2]
    # and the variants do differ: Projected never violates, Vanilla does on this budget, and the
    # penalty changes what Penalized learns
    assert not np.any(out["projected"].blocks.safety.cost) and np.any(out["vanilla"].blocks.safety.cost)
    assert not np.array_equal(out["penalized"].q, out["vanilla"].q)
