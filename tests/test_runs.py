"""Run directories, checkpoints, kill-and-resume, sweeps (process pool and Ray) and reports."""

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cbfrl import algos, checkpoints, cli, monitor, records, report, runs, sweep
from cbfrl.__main__ import main
from cbfrl.algos import dqn, po, qlearning
from tests.processes import interrupt_after_rows, kill_after_rows

# a small DQN run: 12 blocks of 500 steps, a few seconds after compilation
DQN_FLAGS = [
    "--env", "CartPole-v1", "--safety", "projected", "--seed", "3", "--total-steps", "6000",
    "--eval-every", "500", "--buffer-size", "2000", "--learning-starts", "500", "--batch-size", "64",
    "--eval-episodes", "3",
]  # fmt: skip


def _cbfrl(*args: str) -> list[str]:
    return [sys.executable, "-m", "cbfrl", *args]


def _train(runs_dir: Path, name: str) -> subprocess.Popen:
    cmd = _cbfrl("train", "dqn", *DQN_FLAGS, "--runs", str(runs_dir), "--name", name)
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_sigkill_mid_run_then_resume_equals_an_uninterrupted_run(tmp_path):
    reference = _train(tmp_path, "reference")
    killed = _train(tmp_path, "killed")
    rows = tmp_path / "killed" / "metrics.jsonl"
    kill_after_rows(killed, rows, 2)
    assert not (tmp_path / "killed" / "summary.json").exists()
    assert 2 <= len(runs.read_rows(rows)) < 12  # it was stopped mid-way
    _, err = reference.communicate(timeout=300)
    assert reference.returncode == 0, err

    resumed = subprocess.run(_cbfrl("train", "--resume", str(tmp_path / "killed")), capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming after block" in resumed.stderr
    # the same rows, bit for bit, none duplicated or missing
    assert rows.read_text() == (tmp_path / "reference" / "metrics.jsonl").read_text()
    assert [r["block"] for r in runs.read_rows(rows)] == list(range(12))
    # and the same final carry: parameters, optimizer state, replay buffer, environment
    a = np.load(tmp_path / "killed" / "checkpoints" / "block-000012.npz")
    b = np.load(tmp_path / "reference" / "checkpoints" / "block-000012.npz")
    assert a.files == b.files and len(a.files) > 20
    for k in a.files:
        if k != "header":
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # a finished run resumes to itself
    again = subprocess.run(_cbfrl("train", "--resume", str(tmp_path / "killed")), capture_output=True, text=True)
    assert again.returncode == 0 and "already finished" in again.stderr
    assert rows.read_text() == (tmp_path / "reference" / "metrics.jsonl").read_text()


def _qrun(tmp_path, **changes) -> runs.Run:
    cfg = replace(qlearning.Config(episodes=60, eval_every=10), **changes)
    return runs.Run("qlearning", "MDP-1", 0, cfg, tmp_path / "q")


def _pporun(tmp_path) -> runs.Run:
    # Penalized-PO behind the shield (Projected-PO has the same carry; it costs twice the compile time)
    cfg = po.Config(iterations=6, eval_every=1, n_envs=2, n_steps=32, epochs=2, minibatches=2, eval_episodes=1)
    return runs.Run("ppo", "CartPole-v1", 0, replace(cfg, shield=True, hidden=(8,)), tmp_path / "p")


@pytest.mark.parametrize("make", [_qrun, _pporun], ids=["qlearning", "ppo"])
def test_resume_from_an_older_checkpoint_drops_and_recomputes_the_rows_after_it(tmp_path, make):
    run = replace(make(tmp_path), checkpoint_every=4)
    runs.execute(run, progress=False)
    full = (run.dir / "metrics.jsonl").read_text()
    assert [p.name for p in checkpoints.listed(run.dir)] == ["block-000004.npz", "block-000006.npz"]
    # as if killed after writing row 5 and half of row 6, before the last checkpoint
    (run.dir / "checkpoints" / "block-000006.npz").unlink()
    (run.dir / "summary.json").unlink()
    lines = full.splitlines(keepends=True)
    assert len(lines) == 6
    (run.dir / "metrics.jsonl").write_text("".join(lines[:5]) + lines[5][:7])
    assert len(runs.read_rows(run.dir / "metrics.jsonl")) == 5
    runs.execute(run, resume=True, progress=False)
    assert (run.dir / "metrics.jsonl").read_text() == full
    assert json.loads((run.dir / "summary.json").read_text())["last"] == json.loads(lines[-1])


def test_run_directories_refuse_mixups_and_bad_files(tmp_path):
    run = _qrun(tmp_path)
    runs.execute(run, progress=False)
    with pytest.raises(FileExistsError, match="--resume"):
        runs.execute(run, progress=False)
    with pytest.raises(ValueError, match="different run"):
        runs.execute(_qrun(tmp_path, gamma=0.9), resume=True, progress=False)
    with pytest.raises(FileNotFoundError, match="not a run directory"):
        runs.resume(tmp_path / "nothing")
    data = json.loads((run.dir / "config.json").read_text())
    assert runs.Run.from_json(data, run.dir) == run
    with pytest.raises(ValueError, match="version"):
        runs.Run.from_json({**data, "version": 99}, run.dir)
    with pytest.raises(ValueError, match="lacks"):
        runs.Run.from_json({k: v for k, v in data.items() if k != "seed"}, run.dir)
    with pytest.raises(ValueError, match="does not know"):
        runs.Run.from_json({**data, "config": {**data["config"], "learning_rate_typo": 1}}, run.dir)
    # a checkpoint of one config does not load into another's carry
    ckpt = checkpoints.listed(run.dir)[-1]
    other = runs._program(runs.Run("qlearning", "MDP-2", 0, run.config, tmp_path / "o")).init
    with pytest.raises(ValueError, match="leaf"):
        checkpoints.load(ckpt, other)
    with pytest.raises(ValueError, match="CartPole"):
        runs.Run("qlearning", "CartPole-v1", 0, run.config, tmp_path / "x")
    with pytest.raises(TypeError, match="Config"):
        runs.Run("dqn", "CartPole-v1", 0, run.config, tmp_path / "x")
    with pytest.raises(ValueError, match="checkpoint_every"):
        runs.Run("qlearning", "MDP-1", 0, run.config, tmp_path / "x", checkpoint_every=0)
    assert main(["train", "dqn", "--env", "Pendulum-v1"]) == 2  # not a task of dqn's, nor an import path
    assert main(["train", "qlearning", "--name", "../elsewhere"]) == 2
    assert main(["train", "qlearning", "--runs", str(tmp_path), "--name", "q"]) == 2  # exists: --resume it
    with pytest.raises(SystemExit) as exit_:  # tyro's usage error, as for every flag of cbfrl train
        main(["train", "--resume"])
    assert exit_.value.code == 2
    with pytest.raises(ValueError, match="algorithm"):
        runs.Run.from_json({**data, "algo": "sac"}, run.dir)


def test_a_run_recorded_before_a_default_changed_resumes_as_it_was_run(tmp_path):
    """A DQN run's config.json from before ``ensemble_select`` existed reads as the online choice
    it was trained with, not the new default; one that records the field keeps it. The same for a
    PPO run from before ``condition_input``."""
    from cbfrl.algos import dqn

    run = runs.Run("dqn", "CartPole-v1", 0, dqn.Config(variant="ensembled"), tmp_path / "e")
    data = json.loads(json.dumps(run.to_json()))
    assert runs.Run.from_json(data, run.dir).config.ensemble_select == "target"
    older = {**data, "config": {k: v for k, v in data["config"].items() if k != "ensemble_select"}}
    assert runs.Run.from_json(older, run.dir).config == replace(run.config, ensemble_select="online")
    # Projected-PO held the raw mean's condition before ``condition_input`` existed
    run = runs.Run("ppo", "CartPole-v1", 0, po.Config(variant="projected"), tmp_path / "p")
    data = json.loads(json.dumps(run.to_json()))
    assert runs.Run.from_json(data, run.dir).config.condition_input == "executed"
    older = {**data, "config": {k: v for k, v in data["config"].items() if k != "condition_input"}}
    assert runs.Run.from_json(older, run.dir).config == replace(run.config, condition_input="mean")


def test_sweep_on_local_ray_cluster_equals_the_process_pool_and_reports(tmp_path):
    if not os.environ.get("CBFRL_REQUIRE_RAY"):  # CI sets it: there the test must run
        pytest.importorskip("ray")
    flags = ["qlearning", "--envs", "MDP-1", "--safety", "vanilla", "projected", "--seeds", "0", "1"]
    flags += ["--episodes", "40", "--eval-every", "10", "--workers", "2"]
    assert main(["sweep", *flags, "--out", str(tmp_path / "pool")]) == 0
    assert main(["sweep", *flags, "--out", str(tmp_path / "ray"), "--backend", "ray"]) == 0
    names = sorted(p.name for p in (tmp_path / "pool").iterdir() if p.is_dir())
    assert len(names) == 4
    for name in names:
        a = (tmp_path / "pool" / name / "metrics.jsonl").read_text()
        assert a and a == (tmp_path / "ray" / name / "metrics.jsonl").read_text()
    listed = json.loads((tmp_path / "ray" / "sweep.json").read_text())
    assert listed["backend"] == "ray" and len(listed["runs"]) == 4

    assert main(["report", str(tmp_path / "pool"), "--out", str(tmp_path / "rep"), "--last", "2"]) == 0
    md = (tmp_path / "rep" / "report.md").read_text()
    assert (tmp_path / "rep" / "curves-MDP-1.png").read_bytes()[:4] == b"\x89PNG"
    # the table's cells are the mean ± std over seeds of each run's numbers
    rows = {s: runs.read_rows(tmp_path / "pool" / f"qlearning-MDP-1-projected-s{s}" / "metrics.jsonl") for s in (0, 1)}
    ner = np.array([np.mean([r["ner"] for r in rows[s][-2:]]) for s in (0, 1)])
    cost = np.array([sum(r["cost"] for r in rows[s]) for s in (0, 1)])
    line = next(x for x in md.splitlines() if "| projected |" in x)
    assert f"{ner.mean():.3f} ± {ner.std():.3f}" in line and f"{cost.mean():.1f} ± {cost.std():.1f}" in line
    assert cost.sum() == 0  # projected Q-learning never executes a forbidden action
    assert sum(r["cost"] for r in runs.read_rows(tmp_path / "pool" / "qlearning-MDP-1-vanilla-s0" / "metrics.jsonl"))


def test_parallel_map_checks_and_orders():
    assert sweep.parallel_map(abs, [-3, 1, -2], backend="thread") == [3, 1, 2]
    with pytest.raises(ValueError, match="backend"):
        sweep.parallel_map(abs, [1], backend="mpi")
    with pytest.raises(ValueError, match="workers"):
        sweep.parallel_map(abs, [1], workers=0)
    with pytest.raises(ValueError, match="twice"):
        sweep.sweep(sweep.sweep_command(algos.ALGORITHMS["qlearning"])(seeds=(0, 0)))
    with pytest.raises(FileNotFoundError):
        report.load_runs([Path("/nonexistent/runs")])


def test_process_workers_share_the_cpus_among_their_engine_threads(monkeypatch):
    """Two workers on this machine's CPUs step their MuJoCo envs in half of them each (at least
    one); a number the user set is kept."""
    from tests.processes import engine_threads

    monkeypatch.delenv("CBFRL_MUJOCO_THREADS", raising=False)
    cpus = len(os.sched_getaffinity(0))
    assert sweep.parallel_map(engine_threads, [0, 1], workers=2) == [max(1, min(2, cpus // 2))] * 2
    assert sweep.parallel_map(engine_threads, [0], workers=1) == [min(2, cpus)]
    monkeypatch.setenv("CBFRL_MUJOCO_THREADS", "3")
    assert sweep.parallel_map(engine_threads, [0, 1], workers=2) == [3, 3]


def test_ctrl_c_checkpoints_the_block_and_a_corrupt_checkpoint_falls_back(tmp_path):
    """SIGINT mid-run: the process ends with 130 after the current block, checkpointed, and says how to
    continue; the resumed run equals an uninterrupted one. A truncated latest checkpoint is skipped
    with a warning for the one before, whose later rows are recomputed."""
    reference = _train(tmp_path, "reference")
    stopped = _train(tmp_path, "stopped")
    rows = tmp_path / "stopped" / "metrics.jsonl"
    interrupt_after_rows(stopped, rows, 2)
    _, err = stopped.communicate(timeout=300)
    assert stopped.returncode == 130, err
    assert f"continue with `cbfrl train --resume {tmp_path / 'stopped'}`" in " ".join(err.split())
    done = len(runs.read_rows(rows))
    assert 2 <= done < 12 and checkpoints.listed(tmp_path / "stopped")[-1].name == f"block-{done:06d}.npz"
    _, err = reference.communicate(timeout=300)
    assert reference.returncode == 0, err

    ckpts = checkpoints.listed(tmp_path / "stopped")
    assert len(ckpts) == 2
    ckpts[-1].write_bytes(ckpts[-1].read_bytes()[:1000])  # torn
    resumed = subprocess.run(_cbfrl("train", "--resume", str(tmp_path / "stopped")), capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert "unreadable" in resumed.stderr and f"resuming after block {done - 1}" in resumed.stderr
    assert rows.read_text() == (tmp_path / "reference" / "metrics.jsonl").read_text()


def test_a_finished_run_is_extended_keeping_its_blocks(tmp_path):
    """``--resume DIR --episodes N`` (the algorithm's budget flag) continues a finished run to N:
    the rows already written stay, bit for bit; the new blocks follow; a run extended twice
    resumes like any other; bad extensions are one-line errors."""
    import jax

    run = _qrun(tmp_path)  # 60 episodes, 6 blocks
    runs.execute(run, progress=False)
    before = runs.read_rows(run.dir / "metrics.jsonl")
    runs.extend(run.dir, 100, progress=False)
    after = runs.read_rows(run.dir / "metrics.jsonl")
    assert after[:6] == before and len(after) == 10 and (run.dir / "summary.json").exists()
    assert [r["block"] for r in after] == list(range(10))
    stored = runs.Run.from_json(json.loads((run.dir / "config.json").read_text()), run.dir)
    assert stored.extended == (60,) and stored.config.episodes == 100
    # the new blocks draw keys of their own, and the old ones keep theirs
    keys = jax.random.key_data(runs._block_keys(stored, jax.random.key(0)))
    original = jax.random.key_data(runs._block_keys(run, jax.random.key(0)))
    np.testing.assert_array_equal(keys[:6], original)
    assert not any(np.array_equal(keys[6], k) for k in original)
    # from the command line, a second time (in float64, as this process trains); then the usual
    # resume says it is finished
    env = {**os.environ, "JAX_ENABLE_X64": "1"}
    cmd = [sys.executable, "-m", "cbfrl", "train", "--resume", str(run.dir), "--episodes", "120"]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    assert runs.read_rows(run.dir / "metrics.jsonl")[:10] == after
    assert len(runs.read_rows(run.dir / "metrics.jsonl")) == 12
    again = subprocess.run(cmd[:6], capture_output=True, text=True, env=env)
    assert again.returncode == 0 and "already finished" in again.stderr
    for flags, message in [
        (["--total-steps", "200"], "extended by --episodes N"),
        (["--episodes", "50"], "above the run's 120"),
        (["--episodes", "many"], "Error parsing --episodes"),
        (["--episodes"], "Missing value for argument '--episodes'"),
    ]:
        bad = subprocess.run([*cmd[:6], *flags], capture_output=True, text=True, env=env)
        assert bad.returncode == 2 and message in bad.stderr and "Traceback" not in bad.stderr, bad.stderr


def _tensorboard_scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    """The scalars of the TensorBoard event files in ``folder``, read back from their records
    (TFRecord: length, its CRC, the Event proto, its CRC)."""
    import struct

    from tensorboardX.proto.event_pb2 import Event

    out: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data, at = path.read_bytes(), 0
        while at < len(data):
            (n,) = struct.unpack("<Q", data[at : at + 8])
            event = Event.FromString(data[at + 12 : at + 12 + n])
            at += 12 + n + 4
            for v in event.summary.value:
                out.setdefault(v.tag, []).append((event.step, v.simple_value))
    return out


def test_rows_are_logged_to_tensorboard_and_wandb(tmp_path, monkeypatch):
    """``--tensorboard`` writes every row's scalars at its env step (read back from the event
    files); ``--wandb PROJECT`` logs the same rows to one W&B run per run directory (a stand-in
    module records the calls: the package itself is an optional extra)."""
    pytest.importorskip("tensorboardX")
    import types

    calls = []

    class FakeRun:
        def log(self, scalars, step):
            calls.append(("log", step, scalars))

        def finish(self):
            calls.append(("finish",))

    def init(**kwargs):
        calls.append(("init", kwargs))
        return FakeRun()

    monkeypatch.setitem(sys.modules, "wandb", types.SimpleNamespace(init=init))
    run = replace(_qrun(tmp_path), tensorboard=True, wandb="cbfrl-tests")
    runs.execute(run, progress=False)
    rows = runs.read_rows(run.dir / "metrics.jsonl")
    scalars = _tensorboard_scalars(run.dir / "tensorboard")
    assert [step for step, _ in scalars["ner"]] == [r["step"] for r in rows]
    np.testing.assert_allclose([v for _, v in scalars["eval_return"]], [r["eval_return"] for r in rows], rtol=1e-6)
    assert "block" not in scalars and "cost" in scalars
    fps = [v for _, v in scalars["time/fps"]]  # (the session's speed: TensorBoard's, not the record's)
    assert len(fps) == len(rows) and min(fps) > 0 and not any("time/" in k for k in rows[0])
    assert calls[0][0] == "init" and calls[0][1]["project"] == "cbfrl-tests" and calls[0][1]["resume"] == "allow"
    assert calls[0][1]["config"]["episodes"] == 60
    logged = [c for c in calls if c[0] == "log"]
    assert [c[1] for c in logged] == [r["step"] for r in rows] and calls[-1] == ("finish",)
    assert logged[-1][2]["ner"] == rows[-1]["ner"]
    stored = json.loads((run.dir / "config.json").read_text())["logging"]
    assert stored == {"tensorboard": True, "wandb": "cbfrl-tests"}
    monkeypatch.setitem(sys.modules, "wandb", None)  # not installed
    with pytest.raises(ValueError, match="pip install 'cbfrl\\[wandb\\]'"):
        runs.execute(replace(_qrun(tmp_path / "other"), wandb="x"), progress=False)
    assert not (tmp_path / "other").exists()  # nothing written


def test_the_progress_line_shows_speed_return_cost_and_spi():
    line = monitor.status({"step": 5000, "eval_return": 123.456, "cost": 7, "spi": 95.25}, 1234.5)
    assert line == "step 5000  1,234 steps/s  return 123.5  training cost 7  SPI 95.2"
    assert "SPI n/a" in monitor.status({"step": 1, "eval_return": 0.0, "cost": 0, "spi": None}, 1.0)


def test_ppo_and_dqn_rows_hold_their_training_losses(tmp_path):
    """Each block's row holds the algorithm's losses (``loss/<name>``, means over its updates)
    beside the KL and the safety counters, on both PPO drivers' path and DQN's; TensorBoard and
    W&B log every numeric column, these included."""
    p = runs.execute(_pporun(tmp_path), progress=False)
    rows = runs.read_rows(p / "metrics.jsonl")
    for r in rows:
        assert {"loss/policy", "loss/value", "loss/entropy", "safety/kl", "cost", "spi"} <= set(r)
        assert r["loss/value"] > 0 and np.isfinite(r["loss/policy"])
    # the entropy of a diagonal Gaussian, Σ (log σ + ½ log 2πe), one input, near its start
    log_std = np.asarray(po.Config().log_std_init)
    assert rows[0]["loss/entropy"] == pytest.approx(float(log_std + 0.5 * np.log(2 * np.pi * np.e)), abs=0.05)
    cfg = dqn.Config(total_steps=600, eval_every=300, learning_starts=100, buffer_size=500, eval_episodes=1)
    d = runs.execute(runs.Run("dqn", "CartPole-v1", 0, cfg, tmp_path / "d"), progress=False)
    rows = runs.read_rows(d / "metrics.jsonl")
    assert all(r["loss/td"] > 0 for r in rows) and "safety/kl" not in rows[0]


def test_a_budget_below_the_evaluation_interval_evaluates_once_at_its_end(tmp_path, capsys):
    """``--episodes 5`` (``--iterations 1`` for PPO) under the default ``--eval-every`` trains that
    budget and evaluates after it, saying so, instead of refusing the config; with
    ``--eval-every`` given the config's own check stands."""
    flags = ["qlearning", "--env", "MDP-1", "--runs", str(tmp_path)]
    assert cli.main([*flags, "--episodes", "5"]) == 0
    err = capsys.readouterr().err
    assert "--episodes 5 is below the default --eval-every" in err
    rows = runs.read_rows(tmp_path / "qlearning-MDP-1-projected-s0" / "metrics.jsonl")
    assert len(rows) == 1
    assert cli.main([*flags, "--episodes", "5", "--eval-every", "10", "--name", "x"]) == 2
    assert "eval_every must be in [1, episodes = 5]" in capsys.readouterr().err


def test_a_run_directory_is_run_by_one_process_at_a_time(tmp_path):
    """A second process that resumes a run directory while another runs it would append the same
    blocks twice to ``metrics.jsonl``: it is refused, naming the process that holds it, and the
    directory is as the first left it."""
    run = _qrun(tmp_path)
    runs.execute(replace(run, config=replace(run.config, episodes=20)), progress=False)  # a run to resume
    d = run.dir
    with records.held(d):  # (the lock another process would hold: a separate open file)
        before = (d / "metrics.jsonl").read_bytes()
        with pytest.raises(records.RunInUse, match=f"is being run by process {os.getpid()}"):
            runs.execute(replace(run, config=replace(run.config, episodes=20)), resume=True, progress=False)
        assert (d / "metrics.jsonl").read_bytes() == before
    # released: the same call goes on (here: the run is already finished)
    assert runs.execute(replace(run, config=replace(run.config, episodes=20)), resume=True, progress=False) == d
