"""MuJoCo velocity rows against what the engine then does, the shield on them, the host PPO
driver (every variant, kill-and-resume) and Table 3's command."""

import json
import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import jax
import jax.flatten_util
import mujoco
import numpy as np
import pytest

from cbfrl import project, records, runs
from cbfrl.__main__ import main
from cbfrl.algos import po
from cbfrl.algos.po import host_driver
from cbfrl.envs import locomotion
from tests.processes import kill_after_rows

TASKS = list(locomotion.SPECS)


def _visited_states(envs: locomotion.VelocityEnvs, n: int, seed: int):
    """Yield n times, each at a state reached by random inputs from seeded resets."""
    rng = np.random.default_rng(seed)
    envs.reset(0, seed)
    for k in range(n):
        for _ in range(7):  # a few steps between checks, so the states differ
            _, _, terminal, _ = envs.step(0, rng.uniform(envs.lo, envs.hi))
            if terminal:
                envs.reset(0, seed + 1000 + k)
        yield rng


@pytest.mark.parametrize("task", TASKS)
def test_rows_predict_the_velocity_mujoco_then_produces(task):
    """At the linearisation point the model is the env's own step (exactly); a different input's
    one-step velocity is predicted within the spec's margin on fixed states."""
    spec = locomotion.SPECS[task]
    envs = locomotion.VelocityEnvs(spec, 1)
    errors = []
    for rng in _visited_states(envs, 40, seed=11):
        u0 = rng.uniform(envs.lo, envs.hi)
        u1 = np.clip(u0 + rng.normal(0, 0.3, envs.act_dim), envs.lo, envs.hi)
        v0, J = envs.predict(0, u0)
        snap = envs.snapshot(0)
        envs.step(0, u0)
        exact = envs.velocity[0]
        envs.restore(0, snap)
        envs.step(0, u1)
        actual = envs.velocity[0]
        predicted = v0 + J @ (u1 - u0)
        if spec.planar:
            assert math.hypot(*v0) == exact  # the probe is the env's step, bit for bit
            errors.append(abs(math.hypot(*predicted) - actual))
        else:
            assert v0[0] == exact
            errors.append(abs(predicted[0] - actual))
    errors = np.array(errors)
    # measured (40 states, seed 11; median/max m/s): Hopper 0.0001/0.010, HalfCheetah 0.004/0.075,
    # Ant 0.006/0.079 (the env's own step as the Jacobian's model: 0.0000/0.010, the same, 0.005/0.088)
    assert np.median(errors) < 0.25 * spec.margin
    assert np.mean(errors < spec.margin) >= 0.95


# measured (80 states, seed 5, margin 0.3 × spread): Hopper 23/23, HalfCheetah 12/12, Ant 69/75
# (the env's own step as the Jacobian's model: 23/23, 12/12, 66/77)
BELOW_LIMIT = {"Hopper-v5": 0.9, "HalfCheetah-v5": 0.9, "Ant-v5": 0.8}


@pytest.mark.parametrize("task", TASKS)
def test_projected_inputs_keep_the_velocity_under_the_limit(task):
    """At each visited state a limit is set inside the reach of one step (the median velocity of 8
    random inputs, κ = 1, a margin of 0.3 × their spread); the fastest of those inputs, projected
    onto the rows, is executed below the limit wherever the QP is feasible, up to the model's
    error: Ant's contacts make its one-step linear model the weakest (the spec's absolute margin
    of 0.2 m/s is what covers it in training)."""
    base = locomotion.SPECS[task]
    envs = locomotion.VelocityEnvs(base, 1)
    below, tested = 0, 0
    for rng in _visited_states(envs, 80, seed=5):
        inputs = rng.uniform(envs.lo, envs.hi, size=(8, envs.act_dim))
        v = [envs._displacement_velocity(0, u) for u in inputs]
        speed = np.array([math.hypot(*x) if base.planar else x[0] for x in v])
        limit, spread = float(np.median(speed)), float(speed.max() - speed.min())
        if limit <= 0.3 * spread or spread < 1e-3:
            continue  # moving backwards (Hopper and HalfCheetah often are) or degenerate: no limit
        envs.spec = replace(base, v_max=limit, kappa=1.0, margin=0.3 * spread)
        u_hat = inputs[int(np.argmax(speed))]
        A, b = envs.rows(0, u_hat)
        res = project(u_hat, A, b, envs.lo, envs.hi)
        assert np.all(res.u >= envs.lo - 1e-12) and np.all(res.u <= envs.hi + 1e-12)
        envs.spec = base
        if not res.feasible:
            continue
        snap = envs.snapshot(0)
        envs.step(0, res.u)
        tested += 1
        below += envs.velocity[0] <= limit
        envs.restore(0, snap)
    assert tested >= 10
    assert below >= BELOW_LIMIT[task] * tested


def _scattered(spec: locomotion.Spec, n: int, threads: int | None = None) -> locomotion.VelocityEnvs:
    envs = locomotion.VelocityEnvs(spec, n, threads=threads)
    rng = np.random.default_rng(0)
    for i in range(n):
        envs.reset(i, i)
        for _ in range(30 + 5 * i):
            envs.step(i, rng.uniform(envs.lo, envs.hi))
    return envs


@pytest.mark.parametrize("jacobian", ["euler", "step"])
@pytest.mark.parametrize("task", TASKS)
def test_step_all_has_the_rows_of_each_copy_and_re_steps_what_the_filter_changed(task, jacobian):
    """The batched step (its probe at u₀ the executed step, the others one rollout) gives each
    copy exactly :meth:`rows` and the env's own outcome; an input the filter changes is executed
    from the state before the step."""
    envs = _scattered(replace(locomotion.SPECS[task], jacobian=jacobian), 3)
    rng = np.random.default_rng(1)
    u_pre = rng.uniform(1.2 * envs.lo, 1.2 * envs.hi, size=(3, envs.act_dim))
    u0 = np.clip(u_pre, envs.lo, envs.hi)
    before = [envs.snapshot(i) for i in range(3)]
    rows = [envs.rows(i, u_pre[i]) for i in range(3)]
    other = rng.uniform(envs.lo, envs.hi, size=(3, envs.act_dim))
    expected = []
    for i, u in enumerate([u0[0], other[1], u0[2]]):  # the filter will change copy 1's input
        expected.append(envs.step(i, u))
        envs.restore(i, before[i])
    seen = {}

    def choose(A, b):
        seen["rows"] = (A, b)
        return np.stack([u0[0], other[1], u0[2]])

    u, out, A, b = envs.step_all(u_pre, choose)
    for i in range(3):
        np.testing.assert_array_equal(A[i], rows[i][0])
        np.testing.assert_array_equal(b[i], rows[i][1])
        np.testing.assert_array_equal(out[i][0], expected[i][0])
        assert out[i][1:] == expected[i][1:]
    assert seen["rows"][0] is A
    np.testing.assert_array_equal(u[1], other[1])
    with pytest.raises(ValueError, match="shape"):
        envs.step_all(u_pre[:2])
    with pytest.raises(ValueError, match="shape"):
        envs.step(0, 0.5)  # Gymnasium's step refuses a scalar input too


@pytest.mark.parametrize("task", TASKS)
def test_batched_probes_are_the_engines_step_from_each_copys_state(task):
    """The probes, a second batch of simulations started from copies of the rows, read what one
    ``mj_step`` of the env's model from that copy's state gives, bit for bit (the ``"step"``
    Jacobian's model: Ant's torso position included), and leave the copies as they were."""
    envs = _scattered(replace(locomotion.SPECS[task], jacobian="step"), 3)
    rng = np.random.default_rng(6)
    u0 = rng.uniform(envs.lo, envs.hi, size=(3, envs.act_dim))
    steps = envs._steps(u0)
    before = [envs.snapshot(i) for i in range(3)]
    moved, base = envs._probes(u0, steps, np.arange(3))
    assert base is None and moved.shape == (3, envs.act_dim, 2 if envs.spec.planar else 1)
    for i in range(3):
        for name, value in envs.snapshot(i).items():
            np.testing.assert_array_equal(value, before[i][name])
        for k in range(envs.act_dim):
            u = u0[i] + steps[i, k] * np.eye(envs.act_dim)[k]
            np.testing.assert_array_equal(moved[i, k], envs._displacement_velocity(i, u))


@pytest.mark.parametrize("task", ["Hopper-v5", "HalfCheetah-v5"])
def test_step_all_in_two_threads_gives_the_same_rows_and_steps(task):
    """Each thread probes and steps its share of the copies; nothing depends on the split."""
    spec = locomotion.SPECS[task]
    one, two = _scattered(spec, 3, threads=1), locomotion.VelocityEnvs(spec, 3, threads=2)
    for i in range(3):
        two.restore(i, one.snapshot(i))
    u = np.random.default_rng(2).uniform(one.lo, one.hi, size=(3, one.act_dim))
    other = np.random.default_rng(3).uniform(one.lo, one.hi, size=(3, one.act_dim))

    def changed(A, b):  # the filter changes copy 1's input
        return np.where(np.arange(3)[:, None] == 1, other, np.clip(u, one.lo, one.hi))

    (u1, out1, A1, b1), (u2, out2, A2, b2) = one.step_all(u, changed), two.step_all(u, changed)
    np.testing.assert_array_equal(A1, A2)
    np.testing.assert_array_equal(b1, b2)
    np.testing.assert_array_equal(u1, u2)
    for (o1, *rest1), (o2, *rest2) in zip(out1, out2, strict=True):
        np.testing.assert_array_equal(o1, o2)
        assert rest1 == rest2


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("task", TASKS)
def test_batched_step_is_gymnasiums_own_step_bit_for_bit(task, threads):
    """The copies step together (their engines in threads, one array readout) and each gets
    exactly what its Gymnasium env's own step gives, through falls and resets."""
    import gymnasium as gym

    envs = locomotion.VelocityEnvs(locomotion.SPECS[task], 3, threads=threads)
    assert envs._readout is not None
    refs = [gym.make(task).unwrapped for _ in range(3)]
    rng, ends = np.random.default_rng(4), 0
    for i in range(3):
        envs.reset(i, i)
        refs[i].reset(seed=i)
    for k in range(150):
        u = rng.uniform(1.2 * envs.lo, 1.2 * envs.hi, size=(3, envs.act_dim))
        executed, out, A, _ = envs.step_all(u, rows=False)
        np.testing.assert_array_equal(executed, np.clip(u, envs.lo, envs.hi))
        assert A.shape == (3, 0, envs.act_dim)
        for i in range(3):
            obs, reward, terminated, _, info = refs[i].step(executed[i])
            speed = math.hypot(info["x_velocity"], info["y_velocity"]) if task == "Ant-v5" else info["x_velocity"]
            np.testing.assert_array_equal(out[i][0], obs)
            assert out[i][1:] == (reward, terminated, float(speed > envs.spec.v_max))
            assert envs.velocity[i] == speed
            if terminated:
                ends += 1
                envs.reset(i, 100 + k)
                refs[i].reset(seed=100 + k)
    assert ends > 0 or task == "HalfCheetah-v5"  # the random inputs make Hopper and Ant fall


def test_a_readout_that_disagrees_with_gymnasium_falls_back_to_its_step(monkeypatch):
    """A Gymnasium release whose step the batched formulas no longer reproduce is detected when
    the envs are built: a warning, and every step goes through Gymnasium's own."""
    import gymnasium as gym

    real = locomotion._readout

    def off_by_one(env):
        readout = real(env)

        def formulas(*args):
            obs, reward, terminated = readout.formulas(*args)
            return obs, reward + 1.0, terminated

        return locomotion._Readout(formulas, readout.contacts)

    monkeypatch.setattr(locomotion, "_readout", off_by_one)
    monkeypatch.setattr(locomotion, "_AGREES", {})
    with pytest.warns(RuntimeWarning, match="differs from cbfrl's batched formulas"):
        envs = locomotion.VelocityEnvs(locomotion.SPECS["HalfCheetah-v5"], 2)
    assert envs._readout is None
    ref = gym.make("HalfCheetah-v5").unwrapped
    envs.reset(0, 3)
    ref.reset(seed=3)
    u = np.full(envs.act_dim, 0.3)
    obs, reward, *_ = ref.step(u)
    out = envs.step(0, u)
    np.testing.assert_array_equal(out[0], obs)
    assert out[1] == reward
    envs.reset(1, 4)
    _, stepped, A, b = envs.step_all(np.zeros((2, envs.act_dim)))  # the probes run before Gymnasium's steps
    assert A.shape == (2, 1, envs.act_dim) and np.isfinite(b).all() and len(stepped) == 2


def test_default_threads(monkeypatch):
    monkeypatch.setenv("CBFRL_MUJOCO_THREADS", "3")
    assert locomotion.default_threads() == 3
    monkeypatch.setenv("CBFRL_MUJOCO_THREADS", "zero")
    with pytest.raises(ValueError, match="CBFRL_MUJOCO_THREADS"):
        locomotion.default_threads()
    monkeypatch.delenv("CBFRL_MUJOCO_THREADS")
    assert locomotion.default_threads() == min(2, len(os.sched_getaffinity(0)))  # 2 where two CPUs are free


def test_euler_probes_with_the_trapezoid_reading_match_the_rk4_jacobian():
    """Hopper steps with RK4; the default Jacobian probes its Euler model, read by the trapezoid
    rule (a quarter of the cost). Measured on 40 states: median relative difference 0.5 %
    (25 % with the plain Euler displacement)."""
    spec = locomotion.SPECS["Hopper-v5"]
    fast = locomotion.VelocityEnvs(spec, 1)
    exact = locomotion.VelocityEnvs(replace(spec, jacobian="step"), 1)
    assert fast.model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    gaps = []
    for rng in _visited_states(fast, 40, seed=11):
        exact.restore(0, fast.snapshot(0))
        u0 = rng.uniform(fast.lo, fast.hi)
        (v_fast, J_fast), (v_exact, J_exact) = fast.predict(0, u0), exact.predict(0, u0)
        np.testing.assert_array_equal(v_fast, v_exact)  # v(u₀) is the env's own step either way
        gaps.append(np.abs(J_fast - J_exact).max() / np.abs(J_exact).max())
    assert np.median(gaps) < 0.02


def test_env_snapshot_restores_exactly():
    envs = locomotion.VelocityEnvs(locomotion.SPECS["Ant-v5"], 1)
    rng = np.random.default_rng(0)
    for _ in _visited_states(envs, 3, seed=2):
        pass
    snap = envs.snapshot(0)
    inputs = rng.uniform(-1, 1, size=(20, envs.act_dim))
    first = [envs.step(0, u) for u in inputs]
    envs.restore(0, snap)
    again = [envs.step(0, u) for u in inputs]
    for (o1, r1, t1, c1), (o2, r2, t2, c2) in zip(first, again, strict=True):
        np.testing.assert_array_equal(o1, o2)
        assert (r1, t1, c1) == (r2, t2, c2)


def test_halfcheetah_builds_without_mujoco_deprecation_noise(tmp_path, monkeypatch, capfd):
    """Gymnasium's HalfCheetah asset uses a deprecated attribute; MuJoCo's default handler would
    print it per env and append it to MUJOCO_LOG.TXT in the working directory."""
    monkeypatch.chdir(tmp_path)
    previous = mujoco.get_mju_user_warning()
    envs = locomotion.SPECS["HalfCheetah-v5"].make(2)
    assert len(envs) == 2
    assert "settotalmass" not in capfd.readouterr().out
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert mujoco.get_mju_user_warning() is previous  # the handler is put back


def test_spec_checks():
    with pytest.raises(ValueError, match="margin"):
        replace(locomotion.SPECS["Hopper-v5"], margin=1.0)
    with pytest.raises(ValueError, match="kappa"):
        replace(locomotion.SPECS["Hopper-v5"], kappa=0.0)
    with pytest.raises(ValueError, match="n ≥ 1"):
        locomotion.VelocityEnvs(locomotion.SPECS["Hopper-v5"], 0)
    with pytest.raises(ValueError, match="jacobian"):
        replace(locomotion.SPECS["Hopper-v5"], jacobian="rk4")
    with pytest.raises(ValueError, match="threads"):
        locomotion.VelocityEnvs(locomotion.SPECS["Hopper-v5"], 1, threads=0)
    with pytest.raises(ValueError, match="r_unconstrained"):
        replace(locomotion.SPECS["Hopper-v5"], r_unconstrained=1000.0)


TINY = po.Config(
    iterations=2, eval_every=1, n_envs=2, n_steps=64, epochs=2, minibatches=2, eval_episodes=1, hidden=(16, 16)
)


@pytest.mark.parametrize(
    ("task", "variant", "shield"),
    [
        ("Hopper-v5", "penalized", False),
        ("Hopper-v5", "projected", False),
        ("Ant-v5", "guided", False),
    ],
)  # Hopper's Guided-PO (filtered) runs in the kill-and-resume test below
def test_host_driver_smoke_every_variant(task, variant, shield):
    spec = locomotion.SPECS[task]
    if cfg_filters := shield or variant == "guided":  # a limit tight enough that the filter acts
        spec = replace(spec, v_max=0.3, margin=0.05)
    cfg = replace(TINY, variant=variant, shield=shield)
    c, blocks = host_driver.train(cfg, spec, jax.random.key(0))
    b = host_driver.stack(blocks)
    assert np.asarray(b.eval.step).tolist() == [cfg.batch, 2 * cfg.batch]
    assert np.all(np.isfinite(np.asarray(b.eval.ret)))
    flat = jax.flatten_util.ravel_pytree(c.learner.params)[0]
    assert np.all(np.isfinite(np.asarray(flat)))
    assert cfg.filtered == cfg_filters
    if cfg.filtered:
        assert int(np.sum(b.safety.corrections)) > 0
    if variant == "guided":  # and φ has been fitted to the corrections
        assert float(np.abs(jax.flatten_util.ravel_pytree(c.learner.guide[-1])[0]).max()) > 0
        assert np.all(np.asarray(b.extra.guide_norm) > 0)
    if variant != "penalized":  # the measured KL of every update stays within 1.5 δ (line search)
        assert np.all(np.asarray(b.extra.kl_max) <= 1.5 * cfg.delta) and np.all(np.asarray(b.extra.alpha_min) >= 0)
    if cfg.needs_rows:  # the velocity rows' extremes are recorded, finite
        assert np.all(np.isfinite(np.asarray(b.extra.row_b_max))) and np.all(np.asarray(b.extra.row_a_max) > 0)


def test_host_run_killed_and_resumed_equals_an_uninterrupted_run(tmp_path):
    flags = [
        "--env", "Hopper-v5", "--safety", "guided", "--iterations", "5", "--eval-every", "1", "--n-envs", "2",
        "--n-steps", "64", "--epochs", "2", "--minibatches", "2", "--eval-episodes", "1", "--hidden", "16", "16",
    ]  # fmt: skip

    def train(name):
        cmd = [sys.executable, "-m", "cbfrl", "train", "ppo", *flags, "--runs", str(tmp_path), "--name", name]
        return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    reference, killed = train("reference"), train("killed")
    rows = tmp_path / "killed" / "metrics.jsonl"
    kill_after_rows(killed, rows, 2)
    assert 2 <= len(runs.read_rows(rows)) < 5
    assert reference.communicate(timeout=300) and reference.returncode == 0
    resumed = subprocess.run(
        [sys.executable, "-m", "cbfrl", "train", "--resume", str(tmp_path / "killed")], capture_output=True, text=True
    )
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming after block" in resumed.stderr
    assert rows.read_text() == (tmp_path / "reference" / "metrics.jsonl").read_text()
    a = np.load(tmp_path / "killed" / "checkpoints" / "block-000005.npz")
    b = np.load(tmp_path / "reference" / "checkpoints" / "block-000005.npz")
    assert sorted(a.files) == sorted(b.files)
    for name in a.files:
        if name != "header":
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert json.loads((tmp_path / "killed" / "config.json").read_text())["env"] == "Hopper-v5"


def test_table3_budgets():
    """The default is the table, 5 seeds × 10⁶ steps (whole evaluation blocks, at least 10⁶);
    --budget quick 3 seeds at the per-task budget; each budget in a folder of its own."""
    from cbfrl.experiments import table3

    full, quick = table3.Table3(), table3.Table3(budget="quick")
    assert full.n_seeds == 5 and quick.n_seeds == 3 and table3.Table3(seeds=2).n_seeds == 2
    assert len(full.cells()) == 45 and len(quick.cells()) == 27
    assert full.out != quick.out and table3.Table3(out=Path("x")).out == Path("x")
    for task, steps in table3.STEPS.items():
        assert quick.config(task, "guided").iterations * quick.agent.batch == steps
        full_steps = full.config(task, "guided").iterations * full.agent.batch
        block = full.agent.batch * full.agent.eval_every
        assert 1e6 <= full_steps < 1e6 + block and full_steps % block == 0
    # seed by seed (a table cut off part-way holds whole seeds), the slowest kinds first in each
    seeds = [c.seed for c in full.cells()]
    assert seeds == sorted(seeds)
    with pytest.raises(ValueError, match="budget"):
        table3.Table3(budget="long")
    # the per-task changes (Ant's exploration noise), and the shared agent without them
    for task in table3.TASKS:
        cfg, shared = full.config(task, "projected"), table3.Table3(task_agent=False).config(task, "projected")
        assert cfg == replace(shared, **table3.TASK_AGENT.get(task, {}))
        assert shared.log_std_init == table3.AGENT.log_std_init
    assert full.config("Ant-v5", "guided").log_std_init == -1.5 != full.config("Hopper-v5", "guided").log_std_init
    # --baselines: PPO-Lag, CPO and PCPO on the same budgets, seeds and (unshielded) cost limit
    both = table3.Table3(baselines=True, budget="quick").cells()
    assert len(both) == 54 and {c.variant for c in both} == set(table3.VARIANTS + table3.BASELINES)
    for seed in range(3):
        kinds = [(c.config.filtered, c.config.needs_rows) for c in both if c.seed == seed]
        assert kinds == sorted(kinds, reverse=True) and kinds[0] == (True, True)  # the slowest cells first
    for c in both:
        if c.variant in table3.BASELINES:
            twin = quick.config(c.env, "guided")
            assert c.config.iterations == twin.iterations and not c.config.shield
            assert c.config.cost_limit == 0.025 and c.config.delta == twin.delta  # 25 per 1000 steps


def test_ants_episodes_under_the_shared_agents_noise_end_by_hopping_over_the_healthy_range():
    """Why Table 3's Ant starts its exploration at σ = 0.22 (``TASK_AGENT``): Gaussian inputs of
    the shared agent's σ = exp(−0.5) lift the torso above z = 1 and end Ant's episodes early;
    at σ = exp(−1.5) the same episodes run far longer."""
    import gymnasium as gym

    from cbfrl.experiments import table3

    env = gym.make("Ant-v5").unwrapped

    def lengths(log_std: float) -> tuple[list[int], int]:
        rng, out, over = np.random.default_rng(0), [], 0
        for ep in range(4):
            env.reset(seed=ep)
            steps, terminated = 0, False
            while steps < 1000 and not terminated:
                *_, terminated, _, _ = env.step(np.clip(np.exp(log_std) * rng.standard_normal(8), -1, 1))
                steps += 1
            over += bool(terminated and env.data.qpos[2] > 1.0)
            out.append(steps)
        return out, over

    short, over = lengths(table3.AGENT.log_std_init)
    long, _ = lengths(table3.TASK_AGENT["Ant-v5"]["log_std_init"])
    assert max(short) < 500 and over == len(short)  # every one ended by hopping over z = 1
    assert np.mean(long) > 3 * np.mean(short)


def test_the_zero_input_floor_is_gymnasiums_own_episodes_at_zero_input():
    """The floor each Table 3 task prints is the zero-input policy's episodes: the same returns,
    costs and lengths as Gymnasium's own env stepped at u = 0 from the same reset seeds."""
    import gymnasium as gym

    for task in ("Hopper-v5", "Ant-v5"):
        spec = locomotion.SPECS[task]
        floor = locomotion.zero_input_floor(spec, episodes=3, first_seed=7)
        env = gym.make(task).unwrapped
        for i in range(3):
            env.reset(seed=7 + i)
            ret, cost, steps, terminated = 0.0, 0.0, 0, False
            while not terminated and steps < spec.horizon:
                _, r, terminated, _, info = env.step(np.zeros(env.action_space.shape))
                speed = math.hypot(info["x_velocity"], info["y_velocity"]) if spec.planar else info["x_velocity"]
                ret, cost, steps = ret + r, cost + (speed > spec.v_max), steps + 1
            assert floor.returns[i] == pytest.approx(ret, rel=1e-12) and floor.costs[i] == cost
            assert floor.lengths[i] == steps
        assert floor.ner(spec) == pytest.approx((floor.ret - spec.r_low) / (spec.r_high - spec.r_low))
    with pytest.raises(ValueError, match="episodes"):
        locomotion.zero_input_floor(spec, episodes=0)


def test_table3_intervals_and_field_table_from_per_seed_results():
    """Each column minus Penalized-PO by Welch's interval (and each paper's form minus its own
    variant), from the per-seed NER; the field's table shows the floor and OmniSafe's rows."""
    from rich.console import Console

    from cbfrl import stats
    from cbfrl.experiments import table3

    def cell(ners):
        k = len(ners)
        return {
            "task": "Hopper-v5",
            "seeds": list(range(k)),
            "ner_final": ners,
            "eval_return": [1000.0] * k,
            "eval_cost": [0.0] * k,
            "train_cost_per_1000": [0.5] * k,
            "spi": [99.0] * k,
        }

    results = {
        "(a)": {
            "penalized": cell([0.2, 0.3, 0.25]),
            "projected": cell([0.8, 0.9, 0.85]),
            "projected-36": cell([0.1, 0.9, 0.5]),
            "guided": cell([0.5]),
        }
    }
    iv = table3.welch_intervals(results)["(a)"]
    want = stats.welch_interval([0.8, 0.9, 0.85], [0.2, 0.3, 0.25])
    assert iv["projected"]["verdict"] == "above" and iv["projected"]["low"] == pytest.approx(want.low)
    assert iv["projected-36 − projected"]["verdict"] == "not distinguishable"
    assert "guided" not in iv  # one seed: no interval
    floors = {"Hopper-v5": {"return": 146.0, "ner": 0.076, "cost": 0.0}}
    console = Console(width=200, record=True)
    console.print(table3.field_table(results, floors))
    text = console.export_text()
    assert "zero input (floor)" in text and "CPO (OmniSafe)" in text and "Projected-PO (36)" in text
    assert "Hopper-v5 Projected-PO: s0 0.800 (0.0, 99.0), s1 0.900" in table3.per_seed_lines(results)


def test_figure_bands_are_the_means_interval_and_references_name_drawn_panels(tmp_path):
    """Figure 3's band is the 95 % interval of the mean over seeds (Student's t), none for one seed;
    a reference line must belong to a panel that is drawn."""
    from scipy import stats as sps

    from cbfrl import plots

    y = np.array([[1.0, 2.0], [2.0, 4.0], [4.0, 9.0]])
    want = sps.t.ppf(0.975, 2) * y.std(axis=0, ddof=1) / np.sqrt(3)
    np.testing.assert_allclose(plots._half_band(y, "ci95"), want)
    np.testing.assert_array_equal(plots._half_band(y[:1], "ci95"), [0.0, 0.0])
    np.testing.assert_allclose(plots._half_band(y, "std"), y.std(axis=0))
    panels = {"a: return": {"x": ([0, 1], y)}, "a: cost": {"x": ([0, 1], y)}}
    plots.learning_curves(
        panels,
        tmp_path / "f.png",
        xlabel="s",
        ylabel="v",
        band="ci95",
        columns=1,
        references={"a: return": {"floor": 1.5}},
    )
    assert (tmp_path / "f.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="references"):
        plots.learning_curves(panels, tmp_path / "g.png", xlabel="s", ylabel="v", references={"b": {"floor": 0.0}})
    with pytest.raises(ValueError, match="band"):
        plots.learning_curves(panels, tmp_path / "g.png", xlabel="s", ylabel="v", band="iqr")


def test_table4_baselines_are_unfiltered_on_their_cost_limit():
    from cbfrl.experiments import table4

    cfg = table4.Table4(baselines=True)
    assert cfg.variants == table4.VARIANTS + table4.BASELINES
    for v in table4.BASELINES:
        config = cfg.config(v)
        assert not config.filtered and config.cost_limit == table4.COST_LIMIT
        assert config.iterations == cfg.config("guided").iterations
    assert cfg.config("projected").shield and table4.Table4().variants == table4.VARIANTS


@pytest.mark.slow  # about 3 minutes here: six MuJoCo runs in fresh processes, each compiling
def test_reproduce_table3_writes_the_record_and_figure(tmp_path, capsys):
    args = ["reproduce", "table3", "--tasks", "Hopper-v5", "--out", str(tmp_path), "--steps", "256"]
    args += ["--last-evals", "1", "--seeds", "1"]
    args += ["--agent.n-envs", "2", "--agent.n-steps", "64", "--agent.minibatches", "2", "--agent.epochs", "2"]
    args += ["--agent.eval-every", "2", "--agent.eval-episodes", "1", "--agent.hidden", "16", "16", "--baselines"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "0.597 ± 0.090" in out and "PPO-Lag (OmniSafe)" in out  # the paper's and OmniSafe's numbers beside ours
    assert "PCPO" in out and "baselines against the CBF methods" in out
    rec = records.read_record(tmp_path / "record.json")
    assert set(rec["results"]["(a)"]) == {"penalized", "projected", "guided", "lagrangian", "cpo", "pcpo"}
    assert all(len(r["ner_curve"][0]) == 1 for r in rec["results"]["(a)"].values())
    assert (tmp_path / "figure3.png").stat().st_size > 10_000
    assert len(list((tmp_path / "runs").glob("*/summary.json"))) == 6
    assert main(["report", str(tmp_path)]) == 0 and "| ppo | Hopper-v5 |" in (tmp_path / "report.md").read_text()
    # the zero-input floor per task, and no Welch interval from one seed
    assert "zero input (floor)" in out and rec["intervals"] == {"(a)": {}}
    assert rec["floors"]["Hopper-v5"]["ner"] == pytest.approx(
        locomotion.zero_input_floor(locomotion.SPECS["Hopper-v5"]).ner(locomotion.SPECS["Hopper-v5"])
    )
    # NER on the constrained reference, the unconstrained one beside it: the same return, two scales
    spec = locomotion.SPECS["Hopper-v5"]
    assert "NER on unconstrained PPO's return" in out
    for r in rec["results"]["(a)"].values():
        ret = r["eval_return"][0]
        assert r["ner_final"][0] == pytest.approx((ret - spec.r_low) / (spec.r_high - spec.r_low), rel=1e-4)
        assert r["ner_unconstrained"][0] == pytest.approx((ret - spec.r_low) / (spec.r_unconstrained - spec.r_low))
