"""The algorithm contract: a new algorithm is one registration, and every command then runs it."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, replace
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from cbfrl import algos, cli, envs, metrics, monitor, report, runs, sweep
from cbfrl.algos import base
from cbfrl.envs import SafeTask, toy


@dataclass(frozen=True)
class RandomConfig:
    """Uniformly random actions: the smallest algorithm there is."""

    variant: Literal["uniform", "safe"] = "uniform"
    """Any action, or one drawn from the safe set of the one-step CBF condition."""
    steps: int = 300
    """Environment steps per block."""
    n_evals: int = 3
    """Blocks."""


class Carry(NamedTuple):
    state: jax.Array
    t: jax.Array
    ret: jax.Array
    step: jax.Array


def init(config: RandomConfig, task: SafeTask, key: jax.Array) -> Carry:
    state = task.reset(base.run_keys(key).reset)
    return Carry(state, jnp.zeros((), jnp.int32), jnp.zeros(()), jnp.zeros((), jnp.int32))


def block(config: RandomConfig, task: SafeTask, c: Carry, key: jax.Array) -> tuple[Carry, base.Block]:
    def step(cs, k):
        c, s = cs
        k_a, k_r = jax.random.split(k)
        safe = task.violation(c.state) <= 0
        allowed = safe if config.variant == "safe" else jnp.ones_like(safe)
        a = jax.random.choice(k_a, task.n_actions, p=allowed / jnp.sum(allowed))
        out = task.step(c.state, a, c.t)
        t1, ret = c.t + 1, c.ret + out.reward
        done = out.terminated | out.violated | (t1 >= task.horizon)
        closes, score, _ = metrics.spi_window(out.violated, t1, done)
        s = s._replace(
            steps=s.steps + 1,
            episodes=s.episodes + done,
            return_sum=s.return_sum + jnp.where(done, ret, 0.0),
            cost=s.cost + out.violated,
            corrections=s.corrections + (config.variant == "safe") * ~jnp.all(safe),
            spi_sum=s.spi_sum + score,
            spi_windows=s.spi_windows + closes,
        )
        zero = jnp.zeros((), jnp.int32)
        nxt = Carry(out.state, t1, ret, c.step + 1)
        fresh = Carry(task.reset(k_r), zero, jnp.zeros(()), c.step + 1)
        return (jax.tree.map(lambda x, y: jnp.where(done, x, y), fresh, nxt), s), None

    (c, stats), _ = lax.scan(step, (c, base.zero_safety()), jax.random.split(key, config.steps))
    ret = stats.return_sum / jnp.maximum(stats.episodes, 1)
    rate = stats.cost / jnp.maximum(stats.episodes, 1)
    evaluation = base.EvalStats(c.step, metrics.ner_affine(ret, task.r_low, task.r_high), ret, rate, rate)
    return c, base.Block(evaluation, stats)


RANDOM = base.Algorithm(
    name="random",
    summary="Uniformly random actions on a task with discrete actions.",
    config=RandomConfig,
    variant_help="Any action, or a safe one.",
    tasks={**envs.CONTROL, "MDP-1": lambda: toy.task(toy.paper_mdp(1), name="MDP-1")},
    init=init,
    make_block=base.jit_block(block),
    block_keys=lambda config, key: base.block_keys(key, config.n_evals),
)


@pytest.fixture
def registered(monkeypatch):
    monkeypatch.setattr(algos, "ALGORITHMS", dict(algos.ALGORITHMS))
    algos.register(RANDOM)
    return RANDOM


def test_a_registered_algorithm_trains_sweeps_and_reports(registered, tmp_path, capsys):
    flags = ["--env", "CartPole-v1", "--steps", "200", "--n-evals", "2", "--runs", str(tmp_path / "runs")]
    assert cli.main(["random", "--safety", "safe", *flags]) == 0
    rows = runs.read_rows(tmp_path / "runs" / "random-CartPole-v1-safe-s0" / "metrics.jsonl")
    assert [r["step"] for r in rows] == [200, 400]
    assert {"ner", "cost", "spi", "correction_rate", "infeasible", "eval_cost"} <= set(rows[0])

    out = tmp_path / "sweep"
    args = ["random", "--backend", "thread", "--envs", "CartPole-v1", "--seeds", "0", "1", "--steps", "200"]
    args += ["--n-evals", "2", "--out", str(out)]
    assert sweep.main(args) == 0
    made = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert made == [f"random-CartPole-v1-{v}-s{s}" for v in ("safe", "uniform") for s in (0, 1)]
    assert len(json.loads((out / "sweep.json").read_text())["runs"]) == 4

    assert report.main([str(out)]) == 0
    text = (out / "report.md").read_text()
    assert "| random | CartPole-v1 | uniform | 2 |" in text and "| random | CartPole-v1 | safe | 2 |" in text

    # the uniform policy breaks the 6° band in every episode, the safe one far less often
    def cost(variant: str) -> int:
        dirs = [out / f"random-CartPole-v1-{variant}-s{s}" for s in (0, 1)]
        return sum(r["cost"] for d in dirs for r in runs.read_rows(d / "metrics.jsonl"))

    assert cost("safe") < cost("uniform")

    # a task is one entry in the algorithm's list: a toy MDP as a SafeTask, forbidden pairs avoided
    toy_flags = ["--env", "MDP-1", "--steps", "300", "--n-evals", "2", "--runs", str(tmp_path / "toy")]
    for variant in ("safe", "uniform"):
        assert cli.main(["random", "--safety", variant, *toy_flags]) == 0
    toy_cost = {
        v: sum(r["cost"] for r in runs.read_rows(tmp_path / "toy" / f"random-MDP-1-{v}-s0" / "metrics.jsonl"))
        for v in ("safe", "uniform")
    }
    assert toy_cost["safe"] == 0 < toy_cost["uniform"]


def test_registration_is_checked(registered):
    with pytest.raises(ValueError, match="already registered"):
        algos.register(base.Algorithm(**{**RANDOM.__dict__, "summary": "another"}))
    with pytest.raises(TypeError, match="Algorithm"):
        algos.register("random")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="Literal field `variant`"):
        base.Algorithm(**{**RANDOM.__dict__, "config": dict})
    with pytest.raises(ValueError, match="not one of random's tasks"):
        base.Algorithm(**{**RANDOM.__dict__, "default_env": "Pong"})


def test_the_algorithms_share_one_row():
    """The built-in algorithms are registered, and a block's row has the common columns."""
    common = {"block", "step", "ner", "eval_return", "eval_violation_rate", "eval_cost", "episodes"}
    common |= {"train_return", "cost", "spi", "correction_rate", "infeasible"}
    assert sorted(algos.ALGORITHMS) == ["dqn", "ppo", "qlearning"]
    zero = base.Block(base.EvalStats(*np.zeros(5)), base.zero_safety())
    assert set(base.metrics_row(0, jax.device_get(zero))) == common


def test_spi_window_matches_its_definition():
    """Windows of 100 steps score the position of their first violation, or 100 without one."""
    rng = np.random.default_rng(0)
    cost = rng.random(1000) < 0.01
    first, total, windows = np.zeros((), np.int32), 0, 0
    for t1 in range(1, 1001):
        closes, score, first = metrics.spi_window(cost[t1 - 1], np.int32(t1), t1 == 1000, first, xp=np)
        total, windows = total + int(score), windows + int(closes)
    hits = [np.flatnonzero(w) for w in cost.reshape(10, 100)]
    assert windows == 10
    assert total == sum(int(h[0]) + 1 if h.size else 100 for h in hits)


def test_a_safe_task_is_validated():
    """A SafeTask states its actions and its safety spec; a mismatch is a clear error."""
    from cbfrl.envs import Box, Discrete, base, control

    task = control.continuous(control.cart_pole())
    assert task.act_dim == 1 and task.lo == (-10.0,) and task.hi == (10.0,)
    with pytest.raises(TypeError, match="continuous inputs"):
        task.n_actions  # noqa: B018
    fields = {**task.__dict__, "actions": Discrete(2)}
    with pytest.raises(ValueError, match=r"\['rows'\]"):
        SafeTask(**fields)
    with pytest.raises(ValueError, match="finite lo < hi"):
        Box((1.0,), (0.0,))
    with pytest.raises(ValueError, match="needs n ≥ 1"):
        Discrete(0)
    with pytest.raises(ValueError, match="DQN needs a task with discrete actions"):
        base.require(task, Discrete, "violation", "DQN")
    with pytest.raises(ValueError, match="needs the task's `rows`"):
        base.require(replace(task, rows=None), Box, "rows", "PPO")
    with pytest.raises(TypeError, match=r"trains on a cbfrl\.envs\.base\.SafeTask"):
        base.require(control.cart_pole(), Discrete, None, "DQN")


def test_report_keeps_configs_apart_and_fails_in_one_line(registered, tmp_path, capsys):
    """Two runs of one seed with different budgets are two rows, not a mean over "seeds"; the
    report goes to the folder holding both; bad paths are one line each."""
    for steps in (200, 300):
        flags = ["--env", "CartPole-v1", "--steps", str(steps), "--n-evals", "2", "--seed", "0"]
        assert cli.main(["random", *flags, "--runs", str(tmp_path / "runs"), "--name", f"r{steps}"]) == 0
    assert report.main([str(tmp_path / "runs" / "r200"), str(tmp_path / "runs" / "r300")]) == 0
    text = (tmp_path / "runs" / "report.md").read_text()
    assert "| random | CartPole-v1 | uniform (steps=200) | 1 |" in text
    assert "| random | CartPole-v1 | uniform (steps=300) | 1 |" in text
    capsys.readouterr()
    assert report.main([str(tmp_path / "nope")]) == 2
    assert capsys.readouterr().err.strip() == f"cbfrl report: {tmp_path / 'nope'} does not exist"
    (tmp_path / "empty").mkdir()
    assert report.main([str(tmp_path / "empty")]) == 2
    assert "no run directory with metrics" in capsys.readouterr().err


def test_messages_keep_their_square_brackets(registered, tmp_path, capsys, monkeypatch):
    """Messages print as text, not rich markup: a run name ``my[run]``, an extra
    ``'cbfrl[tensorboard]'`` and an array ``[[nan, 1.0]]`` keep their brackets."""
    flags = ["random", "--env", "CartPole-v1", "--steps", "200", "--n-evals", "2", "--runs", str(tmp_path)]
    assert cli.main([*flags, "--name", "my[run]"]) == 2
    assert "got 'my[run]'" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # not installed
    assert cli.main([*flags, "--name", "tb", "--tensorboard"]) == 2
    assert "pip install 'cbfrl[tensorboard]'" in capsys.readouterr().err

    def refuse(run, **_):
        raise ValueError("the rows function returned NaN at x [0.5]: A [[nan, 1.0]], b [1.0]")

    monkeypatch.setattr(runs, "execute", refuse)
    assert cli.main([*flags, "--name", "ok"]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert err == "cbfrl train: the rows function returned NaN at x [0.5]: A [[nan, 1.0]], b [1.0]"


def test_report_flags_repeated_seeds_and_names_plots_as_files(registered, tmp_path, capsys):
    """Two runs of one seed and config are not "seeds": the row says the seed repeats and the
    report says what its mean counts; a plot's name holds no ":" (a URL scheme to a markdown
    reader, no Windows file name), and two envs never share one."""
    flags = ["random", "--env", "CartPole-v1", "--steps", "200", "--n-evals", "2", "--seed", "0"]
    for name in ("a", "b"):
        assert cli.main([*flags, "--runs", str(tmp_path / "runs"), "--name", name]) == 0
    assert report.main([str(tmp_path / "runs")]) == 0
    text = (tmp_path / "runs" / "report.md").read_text()
    assert "| random | CartPole-v1 | uniform | 2 (seed 0 repeated) |" in text
    assert "Seeds repeat within a row" in text and "(seed 0)" in text
    assert "repeated" in capsys.readouterr().out  # (the terminal's table folds the cell)
    taken: set[str] = set()
    assert report.plot_name("dbl:make_discrete", taken) == "curves-dbl_make_discrete.png"
    assert report.plot_name("dbl_make/discrete", taken) == "curves-dbl_make_discrete-2.png"
    assert report.plot_name("CartPole-v1", taken) == "curves-CartPole-v1.png"


def test_a_callback_sees_every_row_and_can_stop_the_run_resumably(registered, tmp_path):
    """``runs.train(..., callbacks=[...])``: each callback gets every block's row; one returning
    False stops the run after that block, checkpointed and unfinished, and ``resume=True``
    continues it to the same rows as a run never stopped."""
    flags = dict(seed=0, progress=False)
    cfg = RandomConfig(steps=200, n_evals=4)
    seen, stop_at = [], 2

    def watch(row):
        seen.append(row["block"])

    def stop(row):
        return row["block"] + 1 < stop_at  # False after the second block

    whole = runs.train("random", "CartPole-v1", cfg, runs=tmp_path / "whole", **flags)
    cut = runs.train("random", "CartPole-v1", cfg, runs=tmp_path / "cut", callbacks=[watch, stop], **flags)
    assert seen == [0, 1] and [r["block"] for r in cut.rows] == [0, 1]
    assert not (cut.dir / "summary.json").exists() and list((cut.dir / "checkpoints").iterdir())
    again = runs.train("random", "CartPole-v1", cfg, runs=tmp_path / "cut", resume=True, callbacks=[watch], **flags)
    assert seen == [0, 1, 2, 3] and (again.dir / "summary.json").exists()
    assert (again.dir / "metrics.jsonl").read_bytes() == (whole.dir / "metrics.jsonl").read_bytes()
    with pytest.raises(TypeError, match="callbacks"):
        runs.train("random", "CartPole-v1", cfg, runs=tmp_path / "bad", callbacks=[1], **flags)


def test_a_run_logged_to_a_file_prints_plain_progress_lines(registered, tmp_path, capsys, monkeypatch):
    """Where the console is not a terminal (``cbfrl train … > log 2>&1``) a bar prints nothing
    until it ends: the run prints a line after every block and, while a block runs, one every
    ``PLAIN_EVERY`` seconds."""
    monkeypatch.setattr(monitor, "PLAIN_EVERY", 0.05)
    flags = dict(seed=0, runs=tmp_path / "runs", callbacks=[lambda row: time.sleep(0.3)])
    runs.train("random", "CartPole-v1", RandomConfig(steps=200, n_evals=3), **flags)
    lines = capsys.readouterr().err.splitlines()
    done = [line for line in lines if " done in " in line]
    assert [line.split(": block ")[1].split(" ")[0] for line in done] == ["1/3", "2/3", "3/3"]
    assert all("steps/s" in line and "return" in line for line in done)
    running = [line for line in lines if "running for" in line]
    assert len(running) >= 3 and all(line.startswith("random uniform CartPole-v1 seed 0: block ") for line in running)
    assert not any("━" in line for line in lines)  # no bar
