"""policy.npz: every algorithm's deterministic policy, saved as data, loaded without the algorithm,
equal to what the learner computes; evaluation with and without the filter; clear failures."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cbfrl
from cbfrl import algos, checkpoints, evaluate, nets, policies, runs, tasks
from cbfrl.algos import dqn, qlearning
from cbfrl.algos.dqn import learner
from cbfrl.envs import toy


def _carry(trained, algo: str, config, env: str):
    """The carry of a finished run's last checkpoint."""
    algorithm = algos.ALGORITHMS[algo]
    task = tasks.make_task(algorithm, env)
    template = runs._host(algorithm.init(config, task, jax.random.key(0)))
    last = sorted((trained.dir / "checkpoints").glob("block-*.npz"))[-1]
    return task, checkpoints.load(last, template)[0]


def test_dqn_policy_is_the_greedy_q0_and_its_filter_the_projection(tmp_path):
    config = dqn.Config(total_steps=2000, eval_every=1000, learning_starts=500, eval_episodes=2, buffer_size=2000)
    trained = cbfrl.train("dqn", "CartPole-v1", config, runs=tmp_path, progress=False)
    policy = trained.policy
    assert policy.kind == "argmax" and policy.info["filter"] and policy.info["variant"] == "projected"
    task, carry = _carry(trained, "dqn", config, "CartPole-v1")
    states = jax.vmap(task.reset)(jax.random.split(jax.random.key(1), 64))
    obs = np.asarray(jax.vmap(task.observe)(states))
    q0 = jax.tree.map(lambda x: x[0], carry.params)
    greedy = np.argmax(np.asarray(nets.mlp(q0, jax.vmap(lambda s: learner.observe(config, task, s))(states))), axis=1)
    np.testing.assert_array_equal(policy(obs), greedy)
    assert isinstance(policy(obs[0]), int)
    with_filter = evaluate.evaluate(trained.dir, episodes=3)
    assert with_filter.filtered and sum(with_filter.costs) == 0 and with_filter.corrections > 0
    alone = evaluate.evaluate(trained.dir, episodes=3, filter=False)
    assert not alone.filtered and alone.corrections == 0 and alone.infeasible == 0


def test_qlearning_policy_is_the_q_table_and_projected_never_violates(tmp_path):
    config = qlearning.Config(variant="projected", episodes=60, eval_every=30)
    trained = cbfrl.train("qlearning", "MDP-1", config, runs=tmp_path, progress=False)
    policy = trained.policy
    _, carry = _carry(trained, "qlearning", config, "MDP-1")
    n_states = carry.q.shape[0]
    np.testing.assert_array_equal(policy(np.eye(n_states, dtype=np.float32)), np.argmax(np.asarray(carry.q), axis=1))
    mdp = toy.paper_mdp(1)
    projected = np.asarray(qlearning.greedy_policy(config, mdp, jnp.asarray(carry.q)))
    assert not np.asarray(mdp.forbidden)[np.arange(n_states), projected].any()
    result = evaluate.evaluate(trained.dir, episodes=5)
    assert result.filtered and sum(result.costs) == 0
    with pytest.raises(ValueError, match="cannot be drawn"):  # a toy MDP has no drawing
        evaluate.evaluate(trained.dir, video=tmp_path / "mdp.gif")


def test_policy_files_round_trip_and_bad_ones_are_named(tmp_path):
    rng = np.random.default_rng(0)
    net = [{"w": rng.normal(size=(3, 8)).astype(np.float32), "b": np.zeros(8, np.float32)}]
    net.append({"w": rng.normal(size=(8, 2)).astype(np.float32), "b": np.ones(2, np.float32)})
    guide = [{"w": rng.normal(size=(3, 2)).astype(np.float32), "b": np.zeros(2, np.float32)}]
    low, high = -np.ones(2, np.float32), np.ones(2, np.float32)
    p = policies.Policy("mean", net, np.zeros(3, np.float32), np.full(3, 2.0, np.float32), 10.0, guide, low, high)
    policies.save_policy(tmp_path / "policy.npz", p)
    q = policies.load_policy(tmp_path)
    obs = rng.normal(size=(5, 3)).astype(np.float32) * 30
    np.testing.assert_array_equal(q(obs), p(obs))
    x = np.clip(obs / 2, -10, 10)
    hidden = np.maximum(x @ net[0]["w"], 0)
    expected = np.clip(hidden @ net[1]["w"] + 1 + x @ guide[0]["w"], -1, 1)
    np.testing.assert_allclose(q(obs), expected, rtol=1e-5)
    # Stable-Baselines3's predict: (action, state), the same actions, one observation or a batch
    action, state = q.predict(obs, deterministic=True)
    np.testing.assert_array_equal(action, q(obs))
    assert state is None and np.array_equal(q.predict(obs[0])[0], q(obs[0]))
    with pytest.raises(ValueError, match="deterministic"):
        q.predict(obs, deterministic=False)
    with pytest.raises(ValueError, match="recurrent state"):
        q.predict(obs, state=np.zeros(1))
    # not a policy, a truncated one, a missing one
    np.savez(tmp_path / "other.npz", header=np.array('{"format": "something else"}'))
    with pytest.raises(ValueError, match="not a cbfrl policy"):
        policies.load_policy(tmp_path / "other.npz")
    data = (tmp_path / "policy.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="unreadable"):
        policies.load_policy(tmp_path / "cut.npz")
    with pytest.raises(FileNotFoundError, match="no such run"):
        policies.load_policy(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"has no policy\.npz"):
        policies.load_policy(tmp_path / "empty")
    with pytest.raises(ValueError, match="obs must have shape"):
        p(np.zeros(4))
    with pytest.raises(ValueError, match="low, high"):
        policies.Policy("mean", net, np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="episodes"):
        evaluate.evaluate(tmp_path, episodes=0)
    with pytest.raises(FileNotFoundError, match="not a run directory"):
        evaluate.evaluate(tmp_path)
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        evaluate.evaluate(tmp_path, video=tmp_path / "x.avi")


def test_an_mp4_without_ffmpeg_is_one_line_naming_the_extra(tmp_path, monkeypatch):
    """Without imageio's ffmpeg plugin (nor PyAV) an .mp4 is refused in one line that names the
    extra, not imageio's four lines about a temporary file; nothing is left behind."""
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name in ("imageio_ffmpeg", "av") else real(name, *a)
    )
    frames = [np.zeros((8, 8, 3), np.uint8)] * 3
    with pytest.raises(ValueError) as e:
        evaluate.write_video(tmp_path / "v.mp4", frames)
    assert str(e.value) == "an .mp4 needs imageio with ffmpeg: pip install 'cbfrl[video]' (a .gif does not)"
    assert not list(tmp_path.iterdir())
    evaluate.write_video(tmp_path / "v.gif", frames)  # a .gif needs nothing more
    assert (tmp_path / "v.gif").read_bytes()[:3] == b"GIF"
