"""Toy MDPs: generation from a seed, the JAX step, and the Gymnasium env."""

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from cbfrl.envs import toy


@pytest.mark.parametrize("index", [1, 2, 3])
def test_paper_mdps_have_the_paper_sizes_and_a_safe_action_everywhere(index):
    mdp = toy.paper_mdp(index)
    assert (mdp.n_states, mdp.n_actions) == toy.PAPER_SIZES[index - 1]
    np.testing.assert_allclose(mdp.P.sum(-1), 1.0, atol=1e-6)
    assert bool(mdp.safe.any(axis=1).all())
    assert 0.1 < float(mdp.forbidden.mean()) < 0.5
    # the same seed gives the same MDP, another seed another one
    again = toy.paper_mdp(index)
    assert all(np.array_equal(a, b) for a, b in zip(mdp, again, strict=True))
    assert not np.array_equal(mdp.R, toy.paper_mdp(index, seed=1).R)


def test_jax_step_samples_the_transition_matrix():
    mdp = toy.make_mdp(4, 2, seed=3)
    keys = jax.random.split(jax.random.key(0), 40_000)
    s_next, r, violated = jax.vmap(lambda k: toy.step(mdp, jnp.array(1), jnp.array(0), k))(keys)
    freq = np.bincount(np.asarray(s_next), minlength=4) / len(keys)
    np.testing.assert_allclose(freq, mdp.P[1, 0], atol=0.01)
    assert float(r[0]) == float(mdp.R[1, 0]) and bool(violated[0]) == bool(mdp.forbidden[1, 0])


def test_sample_is_inverse_cdf():
    p = jnp.array([0.2, 0.0, 0.5, 0.3])
    u = jnp.array([0.0, 0.19, 0.2, 0.69, 0.71, 0.999999])
    np.testing.assert_array_equal(toy.sample(p, u), [0, 0, 2, 2, 3, 3])


def test_gymnasium_env_passes_the_checker_and_ends_on_violation():
    env = toy.ToyMDPEnv(index=1)
    check_env(env, skip_render_check=True)
    _, info = env.reset(seed=0)
    assert info["safe_actions"].shape == (5,)
    forbidden = np.asarray(env.mdp.forbidden)
    s_bad = int(np.argwhere(forbidden.any(axis=1))[0, 0])
    env._s = s_bad
    a_bad = int(np.argmax(forbidden[s_bad]))
    _, reward, terminated, truncated, info = env.step(a_bad)
    assert terminated and not truncated and info["cost"] == 1.0 and info["violation"]
    assert reward == pytest.approx(float(env.mdp.R[s_bad, a_bad]))


def test_gymnasium_env_truncates_at_the_horizon_and_validates_actions():
    env = toy.ToyMDPEnv(index=1, horizon=7)
    env.reset(seed=1)
    safe_steps = 0
    truncated = terminated = False
    while not (truncated or terminated):
        a = int(np.argmax(env._info()["safe_actions"]))
        _, _, terminated, truncated, info = env.step(a)
        safe_steps += 1
        assert info["cost"] == 0.0
    assert truncated and safe_steps == 7
    with pytest.raises(ValueError, match="action"):
        env.step(99)
    with pytest.raises(ValueError, match="horizon"):
        toy.ToyMDPEnv(horizon=0)
    assert isinstance(env.action_space, gym.spaces.Discrete)


def test_make_mdp_validates():
    with pytest.raises(ValueError, match="n_actions"):
        toy.make_mdp(3, 1, seed=0)
    with pytest.raises(ValueError, match="forbid_prob"):
        toy.make_mdp(3, 2, seed=0, forbid_prob=1.0)
    with pytest.raises(ValueError, match="index"):
        toy.paper_mdp(4)
