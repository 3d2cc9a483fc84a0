"""A task the user writes (examples/my_task.py): trained through cbfrl.train and the CLI, resumed."""

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

import cbfrl
from cbfrl import runs
from cbfrl.algos import ppo

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
sys.path.insert(0, str(EXAMPLES))
import my_task  # noqa: E402

SMALL = ppo.Config(variant="guided", iterations=10, eval_every=5, n_envs=4, n_steps=64, hidden=(16, 16))


def _with(refine: int) -> ppo.Config:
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


def test_bad_user_tasks_are_named():
    with pytest.raises(ValueError, match="module-level function"):
        cbfrl.train("ppo", lambda: my_task.make())
    with pytest.raises(ValueError, match="cannot import"):
        runs.make_task(runs.ALGORITHMS["ppo"], "no_such_module:make")
    with pytest.raises(ValueError, match="choose from"):
        runs.make_task(runs.ALGORITHMS["ppo"], "Pendulum-v1")
    with pytest.raises(ValueError, match="DQN needs a task with discrete actions"):
        cbfrl.train("dqn", my_task.make, progress=False)
