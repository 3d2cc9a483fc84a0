"""A task the user writes (examples/my_task.py): trained through cbfrl.train and the CLI, resumed."""

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

import cbfrl
from cbfrl import algos, checkpoints, runs, tasks
from cbfrl.algos import po
from cbfrl.algos.po import networks

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
sys.path.insert(0, str(EXAMPLES))
import my_task  # noqa: E402

SMALL = po.Config(variant="guided", iterations=10, eval_every=5, n_envs=4, n_steps=64, hidden=(16, 16))


def _with(refine: int) -> po.Config:
    return replace(SMALL, filter_refine=refine)


def test_a_users_task_trains_through_the_python_api(tmp_path):
    """Guided-PO's filter keeps the cart off the wall once its rows are re-linearised where the
    input lands; linearised only at the proposal, the braking barrier (not affine in u) breaks."""
    refined = cbfrl.train("ppo", my_task.make, _with(2), runs=tmp_path)
    assert refined.dir == tmp_path / "ppo-my_task.make-guided-s0"
    assert [r["step"] for r in refined.rows] == [1280, 2560]
    assert sum(r["cost"] for r in refined.rows) == 0 and sum(r["infeasible"] for r in refined.rows) == 0
    assert all(r["eval_cost"] == 0 for r in refined.rows)
    once = cbfrl.train("ppo", my_task.make, _with(0), runs=tmp_path, name="once")
    assert sum(r["cost"] for r in once.rows) > 0
    again = cbfrl.train("ppo", "my_task:make", _with(2), runs=tmp_path, resume=True)  # finished: as it is
    assert again.rows == refined.rows


def test_a_users_task_from_the_command_line_and_resumed(tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(EXAMPLES), os.environ.get("PYTHONPATH", "")])}
    flags = ["--env", "my_task:make", "--safety", "guided", "--filter-refine", "2", "--iterations", "10"]
    flags += ["--eval-every", "5", "--n-envs", "4", "--n-steps", "64", "--runs", str(tmp_path)]
    cmd = [sys.executable, "-m", "cbfrl", "train", "ppo", *flags]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    d = tmp_path / "ppo-my_task.make-guided-s0"
    assert len(runs.read_rows(d / "metrics.jsonl")) == 2
    cmd = [sys.executable, "-m", "cbfrl", "train", "--resume", str(d)]
    resumed = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert resumed.returncode == 0 and "already finished" in resumed.stderr


def test_a_users_task_policy_is_saved_loaded_evaluated_and_drawn(tmp_path):
    """The run keeps its policy (policy.npz, no pickle); loaded, it is the learner's deterministic
    input; a shielded policy evaluated with its filter stays off the wall, without it it does not;
    ``cbfrl eval --video`` writes a GIF
    that reads back frame by frame."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from PIL import Image

    trained = cbfrl.train("ppo", my_task.make, _with(2), runs=tmp_path, progress=False)
    policy = trained.policy
    assert policy.kind == "mean" and policy.info["filter"] and policy.info["step"] == 2560
    algo, task = algos.ALGORITHMS["ppo"], my_task.make()
    template = runs._host(algo.init(SMALL, task, jax.random.key(0)))
    carry, _, _ = checkpoints.load(trained.dir / "checkpoints" / "block-000002.npz", template)
    obs = np.random.default_rng(0).uniform(-1, 1, size=(32, 2)).astype(np.float32)
    learner_u = networks.act(_with(2), carry.learner, jnp.asarray(obs), jax.random.key(0), deterministic=True).u_pre
    np.testing.assert_allclose(policy.scores(obs), learner_u, atol=1e-5)
    u = policy(obs[0])
    assert u.shape == (1,) and u.dtype == np.float32 and -1 <= u[0] <= 1
    # Projected-PO behind the filter: safe with it, not without it, on the same episodes
    shielded = cbfrl.train("ppo", my_task.make, replace(_with(2), variant="projected", shield=True), runs=tmp_path)
    filtered = cbfrl.evaluate.evaluate(shielded.dir, episodes=16)  # the filter, as the run deploys it
    assert filtered.filtered and sum(filtered.costs) == 0 and filtered.corrections > 0
    assert len(filtered.returns) == 16 and filtered.spi == 100.0 and filtered.infeasible == 0
    alone = cbfrl.evaluate.evaluate(shielded.dir, episodes=16, filter=False)
    assert sum(alone.costs) > 0 and alone.corrections == 0 and alone.spi < 100
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(EXAMPLES), os.environ.get("PYTHONPATH", "")])}
    gif = tmp_path / "cart.gif"
    cmd = [sys.executable, "-m", "cbfrl", "eval", str(trained.dir), "--episodes", "2", "--video", str(gif)]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    assert "2 episodes with the filter" in done.stdout and "cost 0.00" in done.stdout
    with Image.open(gif) as im:
        assert im.size == (240, 60) and im.n_frames > 10
        im.seek(im.n_frames - 1)
        assert np.asarray(im.convert("RGB")).std() > 0  # a drawn frame, not a blank one


def test_bad_user_tasks_are_named(tmp_path):
    with pytest.raises(ValueError, match="module-level function"):
        cbfrl.train("ppo", lambda: my_task.make(), runs=tmp_path)
    with pytest.raises(ValueError, match="cannot import"):
        tasks.make_task(algos.ALGORITHMS["ppo"], "no_such_module:make")
    with pytest.raises(ValueError, match="choose from"):
        tasks.make_task(algos.ALGORITHMS["ppo"], "Pendulum-v1")
    with pytest.raises(ValueError, match="DQN needs a task with discrete actions"):
        cbfrl.train("dqn", my_task.make, runs=tmp_path, progress=False)
    assert not any(tmp_path.iterdir())  # no half-made run directory
