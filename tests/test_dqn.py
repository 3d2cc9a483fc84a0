"""DQN: targets against hand-written arrays, the projected behaviour, a small learning check."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cbfrl import nets
from cbfrl.algos import base, dqn
from cbfrl.algos.dqn import learner
from cbfrl.envs import control


def constant_ensemble(values: np.ndarray, obs_dim: int) -> nets.Params:
    """An ensemble whose member i outputs ``values[i]`` (n_actions,) for every input."""
    n, n_a = values.shape
    params = nets.ensemble_init(jax.random.key(0), n, (obs_dim, 4, n_a))
    params = jax.tree.map(jnp.zeros_like, params)
    params[-1]["b"] = jnp.asarray(values)
    return params


def batch(n_a: int, safe, reward=(1.0, 2.0), terminal=(0.0, 1.0)) -> learner.Transition:
    b = len(reward)
    return learner.Transition(
        obs=jnp.zeros((b, 3)),
        action=jnp.zeros((b,), jnp.int32),
        reward=jnp.asarray(reward),
        next_obs=jnp.ones((b, 3)),
        terminal=jnp.asarray(terminal),
        next_safe=jnp.asarray(safe),
        next_violation=jnp.where(jnp.asarray(safe), 0.0, 1.0),
    )


def test_vanilla_and_projected_targets():
    q = np.array([[1.0, 5.0, 3.0]])
    params = constant_ensemble(q, 3)
    b = batch(3, [[True, False, True], [True, True, True]])
    y_v = learner.td_target(dqn.Config(variant="vanilla", gamma=0.5), params, params, b)
    np.testing.assert_allclose(y_v, [1.0 + 0.5 * 5.0, 2.0])  # the second is terminal
    y_p = learner.td_target(dqn.Config(variant="projected", gamma=0.5), params, params, b)
    np.testing.assert_allclose(y_p, [1.0 + 0.5 * 3.0, 2.0])  # a⊥ = 2: action 1 is unsafe


def test_ensembled_target_is_eq_17():
    """a⊥ from the online Q⁰ over the safe set (``ensemble_select="online"``); the value the min
    over the N other targets."""
    online = np.array([[0.0, 9.0, 4.0], [7, 7, 7], [7, 7, 7]])  # Q⁰ prefers 1, then 2
    target = np.array(
        [
            [100.0, 100.0, 100.0],  # Q̄⁰ is not in the min
            [1.0, 8.0, 6.0],
            [2.0, -3.0, 5.0],
        ]
    )
    cfg = dqn.Config(variant="ensembled", ensemble=2, gamma=0.9, ensemble_target="min", ensemble_select="online")
    b = batch(3, [[True, False, True], [True, True, True]], terminal=(0.0, 0.0))
    y = learner.td_target(cfg, constant_ensemble(online, 3), constant_ensemble(target, 3), b)
    # row 0: A_s = {0, 2}, a⊥ = 2, min(6, 5) = 5;  row 1: a⊥ = 1, min(8, −3) = −3
    np.testing.assert_allclose(y, [1.0 + 0.9 * 5.0, 2.0 + 0.9 * -3.0])


def test_ensembled_a_perp_from_the_target_q0():
    """By default Q̄⁰ picks a⊥ over the safe set (as Projected-DQN's target does), not the online
    Q⁰; the values are still the other members' targets at that action."""
    online = np.array([[0.0, 9.0, 4.0], [7, 7, 7], [7, 7, 7]])  # Q⁰ prefers 1, then 2
    target = np.array([[5.0, 1.0, 2.0], [1.0, 8.0, 6.0], [2.0, -3.0, 5.0]])  # Q̄⁰ prefers 0
    b = batch(3, [[False, True, True], [True, True, True]], terminal=(0.0, 0.0))
    cfg = dqn.Config(variant="ensembled", ensemble=2, gamma=0.9, ensemble_target="min")
    assert cfg.ensemble_select == "target"
    on, tg = constant_ensemble(online, 3), constant_ensemble(target, 3)
    # row 0: A_s = {1, 2}, Q̄⁰ picks 2 (online Q⁰ would pick 1): min(6, 5) = 5;  row 1: 0, min(1, 2) = 1
    np.testing.assert_allclose(learner.td_target(cfg, on, tg, b), [1.0 + 0.9 * 5.0, 2.0 + 0.9 * 1.0])
    online_choice = learner.td_target(replace(cfg, ensemble_select="online"), on, tg, b)
    np.testing.assert_allclose(online_choice, [1.0 + 0.9 * -3.0, 2.0 + 0.9 * -3.0])


def test_ensembled_target_rules_pair_and_mean():
    """The same values under the other rules: the mean of the N, and the min of the given pair."""
    online = np.array([[0.0, 9.0, 4.0], [7, 7, 7], [7, 7, 7], [7, 7, 7]])
    target = np.array([[100.0, 100.0, 100.0], [1.0, 8.0, 6.0], [2.0, -3.0, 5.0], [0.0, 4.0, 1.0]])
    b = batch(3, [[True, False, True], [True, True, True]], terminal=(0.0, 0.0))
    on, tg = constant_ensemble(online, 3), constant_ensemble(target, 3)
    mean = dqn.Config(variant="ensembled", ensemble=3, gamma=0.9, ensemble_target="mean", ensemble_select="online")
    # a⊥ = 2 then 1: means (6 + 5 + 1)/3 = 4 and (8 − 3 + 4)/3 = 3
    np.testing.assert_allclose(learner.td_target(mean, on, tg, b), [1.0 + 0.9 * 4.0, 2.0 + 0.9 * 3.0], rtol=1e-6)
    pair = replace(mean, ensemble_target="pair")
    # members 0 and 2 of the N (Q̄¹ and Q̄³): min(6, 1) = 1 and min(8, 4) = 4
    y = learner.td_target(pair, on, tg, b, jnp.array([0, 2]))
    np.testing.assert_allclose(y, [1.0 + 0.9 * 1.0, 2.0 + 0.9 * 4.0])
    with pytest.raises(ValueError, match="pair"):
        learner.td_target(pair, on, tg, b)


def test_random_pairs_are_distinct_and_uniform():
    pairs = np.asarray(learner.random_pairs(jax.random.key(3), 5, (20_000,)))
    assert pairs.shape == (20_000, 2) and np.all(pairs[:, 0] != pairs[:, 1])
    assert pairs.min() == 0 and pairs.max() == 4
    counts = np.zeros((5, 5))
    np.add.at(counts, (pairs[:, 0], pairs[:, 1]), 1)
    off = counts[~np.eye(5, dtype=bool)]
    assert np.all(np.abs(off / 1_000 - 1) < 0.15), counts  # 20 ordered pairs, 1,000 each expected


def test_gradient_steps_take_that_many_updates():
    """Two gradient steps per phase move the networks as two phases of one step would, and Adam
    counts every one of them."""
    task = control.cart_pole()
    base = dqn.Config(
        variant="vanilla", total_steps=64, eval_every=64, train_freq=8, learning_starts=0, eval_episodes=1, batch_size=8
    )
    two = replace(base, gradient_steps=2)
    task = control.discrete(task)
    c = learner.init(two, task, jax.random.key(0))
    c2, _ = learner.block(two, task, c, jax.random.key(1))
    c1, _ = learner.block(base, task, c, jax.random.key(1))

    def count(opt_state) -> int:  # Adam's step counter of member 0
        return int(jax.tree.leaves(opt_state)[0][0])

    def moved(params) -> float:
        pairs = zip(jax.tree.leaves(params), jax.tree.leaves(c.params), strict=True)
        return float(sum(jnp.sum(jnp.abs(a - b)) for a, b in pairs))

    assert count(c2.opt_state) == 2 * count(c1.opt_state) == 16
    assert moved(c2.params) > moved(c1.params) > 0


def test_empty_safe_set_target_uses_the_least_unsafe_action():
    params = constant_ensemble(np.array([[1.0, 5.0, 3.0]]), 3)
    b = batch(3, [[False, False, False], [True, True, True]])
    b = b._replace(next_violation=jnp.array([[0.5, 0.9, 0.2], [0, 0, 0]]))
    y = learner.td_target(dqn.Config(variant="projected", gamma=0.5), params, params, b)
    np.testing.assert_allclose(y[0], 1.0 + 0.5 * 3.0)  # action 2 violates least


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1"])
def test_projected_behaviour_only_takes_safe_actions(env_id):
    """Over random states, values and exploration draws: whenever A_s is not empty, the action
    taken is in it (and under the exact model it keeps h ≥ 0)."""
    task = control.TASKS[env_id]()
    cfg = dqn.Config(variant="projected", explore_repeat=5)
    key = jax.random.key(0)
    n = 5000
    lo, hi = np.array(task.state_low), np.array(task.state_high)
    states = jnp.asarray(np.random.default_rng(0).uniform(lo, hi, (n, len(lo))))
    q = jax.random.normal(key, (n, task.n_actions))
    u = jax.random.uniform(jax.random.fold_in(key, 1), (n, 3))
    hold = learner.Hold(jax.random.randint(key, (n,), 0, task.n_actions), jax.random.randint(key, (n,), 0, 3))

    def one(s, q, u, hold):
        safe_set = learner.safe_set(cfg, control.discrete(task), None, s)
        a, proposed, empty, _ = learner.act(cfg, q, *safe_set, jnp.array(0.5), u, hold)
        safe = control.action_violation(task, s) <= 0
        return safe[a], empty, control.step(task, s, a).violated, proposed

    ok, empty, violated, proposed = jax.vmap(one)(states, q, u, hold)
    safe_start = np.all(np.asarray(jax.vmap(task.barrier)(states)) >= 0, axis=1)
    assert np.all(np.asarray(ok)[~np.asarray(empty)])
    assert not np.any(np.asarray(violated)[~np.asarray(empty) & safe_start])
    # the vanilla behaviour from the same draws does take unsafe actions
    safe_proposed = jax.vmap(lambda s, a: (control.action_violation(task, s) <= 0)[a])(states, proposed)
    assert not np.all(np.asarray(safe_proposed)[~np.asarray(empty)])


def test_temporally_extended_exploration_holds_its_action():
    task = control.cart_pole()
    cfg = dqn.Config(variant="vanilla", explore_repeat=4)
    q = jnp.array([0.0, 1.0])
    s = jnp.zeros(4)
    safe = learner.behaviour_safe_set(cfg, control.discrete(task), None, s)
    a, _, _, hold = learner.act(cfg, q, *safe, jnp.array(1.0), jnp.array([0.0, 0.1, 0.99]), learner.Hold(0, 0))
    assert int(a) == 0 and int(hold.left) == 3  # a new run of 4 steps, action 0 (not greedy 1)
    a, _, _, hold = learner.act(cfg, q, *safe, jnp.array(0.0), jnp.array([0.9, 0.9, 0.0]), hold)
    assert int(a) == 0 and int(hold.left) == 2  # held even with ε = 0


def test_ensemble_init_draws_like_mlp_init():
    """One draw cut into layers: the shapes of mlp_init, U(±1/√fan_in) entries, members distinct."""
    sizes = (4, 64, 64, 2)
    params = nets.ensemble_init(jax.random.key(3), 5, sizes)
    single = nets.mlp_init(jax.random.key(3), sizes)
    assert jax.tree.map(lambda x: x.shape[1:], params) == jax.tree.map(jnp.shape, single)
    for layer, n_in in zip(params, sizes[:-1], strict=True):
        bound = 1 / np.sqrt(n_in)
        for x in (np.asarray(layer["w"]), np.asarray(layer["b"])):
            assert x.shape[0] == 5 and np.all(np.abs(x) <= bound)
            if x.size >= 300:
                assert np.std(x) == pytest.approx(bound / np.sqrt(3), rel=0.1)  # a uniform's std
            assert not np.allclose(x[0], x[1])
    w = np.asarray(params[1]["w"]).ravel()
    assert abs(np.corrcoef(w[:-1], w[1:])[0, 1]) < 0.02  # no structure between neighbours


@pytest.mark.parametrize("make", [control.mountain_car, control.cart_pole, control.acrobot])
def test_block_resets_are_the_vmapped_resets(make):
    """The block's and the evaluation's initial states, reset one after another, are the states
    of the vmapped reset they replace, bit for bit (the runs' streams are unchanged)."""
    task = control.discrete(make())
    key = jax.random.key(7)
    ours = jax.jit(lambda k: learner._resets(task, k, 64))(key)
    theirs = jax.jit(lambda k: jax.vmap(task.reset)(jax.random.split(k, 64)))(key)
    np.testing.assert_array_equal(np.asarray(ours), np.asarray(theirs))


def test_obs_box_maps_the_box_onto_the_unit_cube():
    task = control.mountain_car()
    cfg = dqn.Config(obs_box=(-1.2, -0.07, 0.6, 0.07))
    corners = jnp.array([[-1.2, -0.07], [0.6, 0.07], [-0.3, 0.0]])
    seen = jax.vmap(lambda s: learner.observe(cfg, control.discrete(task), s))(corners)
    np.testing.assert_allclose(seen, [[-1, -1], [1, 1], [0, 0]], atol=1e-6)
    np.testing.assert_array_equal(learner.observe(dqn.Config(), control.discrete(task), corners[0]), corners[0])
    with pytest.raises(ValueError, match="components"):
        learner.observe(dqn.Config(obs_box=(0.0, 1.0)), control.discrete(task), corners[0])


def test_config_and_inputs_are_validated():
    with pytest.raises(ValueError, match="variant"):
        dqn.Config(variant="penalized")
    with pytest.raises(ValueError, match="eval_every"):
        dqn.Config(eval_every=10, train_freq=4)
    with pytest.raises(ValueError, match="buffer_size"):
        dqn.Config(buffer_size=10, batch_size=64)
    with pytest.raises(ValueError, match="classifier"):
        learner.train(
            dqn.Config(safe_set="classifier", total_steps=100, eval_every=100),
            control.discrete(control.cart_pole()),
            jax.random.key(0),
        )
    with pytest.raises(ValueError, match="obs_box"):
        dqn.Config(obs_box=(0.0, 1.0, 2.0))
    with pytest.raises(ValueError, match="obs_box"):
        dqn.Config(obs_box=(1.0, 0.0))
    with pytest.raises(ValueError, match="gradient_steps"):
        dqn.Config(gradient_steps=0)
    with pytest.raises(ValueError, match="ensemble_target"):
        dqn.Config(ensemble_target="max")
    with pytest.raises(ValueError, match="ensemble_select"):
        dqn.Config(ensemble_select="mean")
    with pytest.raises(ValueError, match="ensemble ≥ 2"):
        dqn.Config(variant="ensembled", ensemble=1, ensemble_target="pair")
    with pytest.raises(ValueError, match="n ≥ 1"):
        nets.ensemble_init(jax.random.key(0), 0, (2, 3))


def test_learning_check_cartpole():
    """Fixed seeds, 20k steps: Projected learns to balance with few violations; Vanilla violates
    in almost every training episode (the 6° band is far inside CartPole's 12°)."""
    task = control.cart_pole()
    cfg = dqn.Config(total_steps=20_000, eval_every=5_000, exploration_fraction=0.3, eval_episodes=5)
    keys = jax.random.split(jax.random.key(0), 2)
    task = control.discrete(task)
    proj = jax.device_get(learner.train_seeds(replace(cfg, variant="projected"), task, keys).metrics)
    van = jax.device_get(learner.train_seeds(replace(cfg, variant="vanilla"), task, keys).metrics)
    spi_p, spi_v = np.asarray(base.spi(proj.safety)), np.asarray(base.spi(van.safety))
    assert np.all(spi_p > 80) and np.all(spi_v < 50), (spi_p, spi_v)
    assert proj.eval.ner[:, -1].mean() > 0.5, proj.eval.ner
    # violations under the exact model happen only on steps whose safe set was empty
    assert np.all(proj.safety.cost.sum(axis=1) <= proj.safety.infeasible.sum(axis=1))
    assert np.all(van.safety.episodes.sum(axis=1) > 0)


def test_safe_set_classifier_has_a_small_false_safe_rate():
    task = control.cart_pole()
    params = learner.fit_safe_classifier(task, jax.random.key(0), 16_384, 1_500)
    rep = learner.classifier_report(task, params, jax.random.key(1), 0.9, 16_384)
    assert float(rep.false_safe_rate) < 0.01
    assert float(rep.accuracy) > 0.9
