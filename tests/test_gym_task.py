"""Any Gymnasium env with a safety spec (examples/my_gym_env.py, Gymnasium's own CartPole): PPO and
DQN train on it through cbfrl.train and the CLI, runs resume and extend, policies evaluate."""

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import ClassVar

import gymnasium as gym
import jax
import numpy as np
import pytest

import cbfrl
from cbfrl import runs
from cbfrl.algos import dqn, po
from cbfrl.algos.po import host_driver, updates
from cbfrl.envs.gym_task import GymTask, SafetySpec

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
sys.path.insert(0, str(EXAMPLES))
import my_gym_env  # noqa: E402

PPO = po.Config(variant="guided", iterations=4, eval_every=2, n_envs=2, n_steps=100, hidden=(16, 16), eval_episodes=2)
DQN = dqn.Config(total_steps=3_000, eval_every=1_000, learning_starts=200, eval_episodes=3, hidden=(32, 32))


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(EXAMPLES), os.environ.get("PYTHONPATH", "")])}


def test_guided_po_on_a_users_gymnasium_env_never_breaks_the_limit(tmp_path, capsys):
    """The host driver's filter projects every input onto the spec's rows (exact for the rover),
    so no training or evaluation step goes over the speed limit; the policy evaluates on its env
    and draws an episode with the env's own frames."""
    run = cbfrl.train("ppo", "my_gym_env:make", PPO, spec="my_gym_env:spec", runs=tmp_path)
    assert run.dir == tmp_path / "ppo-my_gym_env.make-guided-s0"
    assert [r["step"] for r in run.rows] == [400, 800]
    assert all(r["cost"] == 0 and r["eval_cost"] == 0 and r["infeasible"] == 0 for r in run.rows)
    assert sum(r["correction_rate"] for r in run.rows) > 0  # the filter did act
    saved = json.loads((run.dir / "config.json").read_text())
    assert (saved["env"], saved["spec"]) == ("my_gym_env:make", "my_gym_env:spec")
    filtered = cbfrl.evaluate.evaluate(run.dir, episodes=2, video=tmp_path / "rover.gif")
    assert filtered.filtered and sum(filtered.costs) == 0 and len(filtered.returns) == 2
    from PIL import Image  # the env's own rgb_array frames, one per step and the reset

    with Image.open(tmp_path / "rover.gif") as gif:  # (Pillow merges identical frames)
        assert gif.size == (200, 40) and 10 < gif.n_frames <= my_gym_env.HORIZON + 1
        gif.seek(gif.n_frames - 1)
    # on another env (half the drag: full throttle would settle at 4× the limit), with its own
    # model's rows: the filter holds the limit there too; the run's rows (twice the drag) do not
    kw = dict(episodes=2, env="my_gym_env:make_low_drag")
    other = cbfrl.evaluate.evaluate(run.dir, spec="my_gym_env:low_drag_spec", **kw)
    wrong_model = cbfrl.evaluate.evaluate(run.dir, spec="my_gym_env:spec", **kw)
    assert other.filtered and sum(other.costs) == 0 and other.corrections > 0
    assert sum(wrong_model.costs) > 0 and other.returns != filtered.returns
    with pytest.raises(ValueError, match="trained on observations of size 2 and 1 input"):
        cbfrl.evaluate.evaluate(run.dir, env="Hopper-v5")
    with pytest.raises(ValueError, match="chooses a continuous input; env 'my_gym_env:make_discrete' takes discrete"):
        cbfrl.evaluate.evaluate(run.dir, env="my_gym_env:make_discrete", spec="my_gym_env:discrete_spec")
    with pytest.raises(ValueError, match="builds a Gymnasium env: give its SafetySpec too"):
        cbfrl.evaluate.evaluate(run.dir, env="my_gym_env:make_low_drag")
    argv = [str(run.dir), "--episodes", "2", "--env", "my_gym_env:make_low_drag", "--spec", "my_gym_env:low_drag_spec"]
    capsys.readouterr()
    assert cbfrl.evaluate.main(argv) == 0
    assert capsys.readouterr().out.strip() == f"{run.dir}: {other.line()}"
    assert cbfrl.evaluate.main([str(run.dir), "--env", "Hopper-v5"]) == 2
    assert "cbfrl eval: the policy was trained on observations of size 2" in capsys.readouterr().err


def test_projected_dqn_on_a_users_gymnasium_env_is_safe_where_vanilla_is_not(tmp_path):
    """A⊥ from the spec's violation: Projected-DQN explores and acts inside the safe set (no step
    over the limit), Vanilla-DQN on the same env and seed goes over it; the greedy policy
    evaluated without its projection breaks the limit, with it it does not."""
    spec = "my_gym_env:discrete_spec"
    projected = cbfrl.train("dqn", "my_gym_env:make_discrete", DQN, spec=spec, runs=tmp_path)
    vanilla = cbfrl.train("dqn", my_gym_env.make_discrete, replace(DQN, variant="vanilla"), spec=spec, runs=tmp_path)
    assert [r["step"] for r in projected.rows] == [1000, 2000, 3000]
    assert sum(r["cost"] for r in projected.rows) == 0 and all(r["eval_cost"] == 0 for r in projected.rows)
    assert sum(r["cost"] for r in vanilla.rows) > 0
    assert projected.rows[-1]["ner"] > 0.5  # it learned to drive (NER 1: the limit all the way)
    with_filter = cbfrl.evaluate.evaluate(projected.dir, episodes=3)
    without = cbfrl.evaluate.evaluate(projected.dir, episodes=3, filter=False)
    assert sum(with_filter.costs) == 0 and with_filter.corrections > 0
    assert sum(without.costs) > 0


def test_a_gymnasium_run_from_the_command_line_resumes_and_extends(tmp_path):
    """``cbfrl train dqn --env ID --spec PATH``; a run stopped after its first block resumes in a
    new process from its checkpoint (the learner and buffer exactly, the episode afresh), and
    ``--resume DIR --total-steps N`` extends it, keeping its rows."""
    flags = ["--env", "my_gym_env:make_discrete", "--spec", "my_gym_env:discrete_spec", "--total-steps", "2000"]
    flags += ["--eval-every", "1000", "--learning-starts", "200", "--hidden", "32", "32", "--runs", str(tmp_path)]
    done = subprocess.run(
        [sys.executable, "-m", "cbfrl", "train", "dqn", *flags], capture_output=True, text=True, env=_env()
    )
    assert done.returncode == 0, done.stderr
    d = tmp_path / "dqn-my_gym_env.make_discrete-projected-s0"
    full = runs.read_rows(d / "metrics.jsonl")
    assert len(full) == 2
    # as if stopped after block 1: the later checkpoint, row and summary gone
    (d / "checkpoints" / "block-000002.npz").unlink()
    (d / "summary.json").unlink()
    (d / "metrics.jsonl").write_text(json.dumps(full[0]) + "\n")
    resumed = subprocess.run(
        [sys.executable, "-m", "cbfrl", "train", "--resume", str(d)], capture_output=True, text=True, env=_env()
    )
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming after block 1 of 2" in resumed.stderr
    rows = runs.read_rows(d / "metrics.jsonl")
    assert rows[0] == full[0] and [r["step"] for r in rows] == [1000, 2000] and rows[1]["cost"] == 0
    cmd = [sys.executable, "-m", "cbfrl", "train", "--resume", str(d), "--total-steps", "3000"]
    extended = subprocess.run(cmd, capture_output=True, text=True, env=_env())
    assert extended.returncode == 0, extended.stderr
    longer = runs.read_rows(d / "metrics.jsonl")
    assert longer[:2] == rows and longer[2]["step"] == 3000


def test_a_registered_gymnasium_id_with_a_spec(tmp_path):
    """Gymnasium's own CartPole, by its id, with a spec of the user's (every action safe while the
    cart is inside |x| < 2, only pushes towards the centre outside): Vanilla and Projected DQN
    train on it, and the run rebuilds the task from its id and the spec's import path."""
    config = dqn.Config(variant="projected", total_steps=1_000, eval_every=500, learning_starts=100, hidden=(16,))
    run = cbfrl.train("dqn", "CartPole-v1", config, spec=cartpole_spec, runs=tmp_path)
    assert run.dir.name == "dqn-CartPole-v1-projected-s0" and len(run.rows) == 2
    assert json.loads((run.dir / "config.json").read_text())["spec"] == f"{__name__}:cartpole_spec"
    assert all(r["episodes"] >= 1 for r in run.rows)


def cartpole_spec() -> SafetySpec:
    def violation(obs):  # actions: push left, push right
        x = float(obs[0])
        return np.array([float(x < -2.0), float(x > 2.0)])

    return SafetySpec(violation=violation, r_low=20.0, r_high=500.0)


def test_runs_on_a_users_gymnasium_env_are_a_function_of_their_seed(tmp_path):
    """Two runs of the same seed on a user's Gymnasium env, DQN and PPO, write the same rows and
    the same policy, byte for byte (the first block's envs restart the episodes init began, from
    their seeds)."""
    for algo, env, spec, cfg in (
        ("dqn", "my_gym_env:make_discrete", "my_gym_env:discrete_spec", DQN),
        ("ppo", "my_gym_env:make", "my_gym_env:spec", replace(PPO, variant="penalized")),
    ):
        a, b = (cbfrl.train(algo, env, cfg, spec=spec, runs=tmp_path / name) for name in ("a", "b"))
        assert (a.dir / "metrics.jsonl").read_bytes() == (b.dir / "metrics.jsonl").read_bytes()
        assert (a.dir / "policy.npz").read_bytes() == (b.dir / "policy.npz").read_bytes()


def test_gym_envs_restore_keeps_the_episode_or_starts_it_again_and_the_time_limit_truncates():
    task = GymTask(my_gym_env.make, my_gym_env.spec)
    envs = task.make(2)
    first = envs.reset(0, 3)
    envs.reset(1, 4)
    for _ in range(5):
        envs.step(0, np.array([1.0]))
    snap = envs.snapshot(0)
    assert envs.restore(0, snap) is None  # the episode under way: nothing to do
    other = task.make(1)  # another instance (a resumed run's) has never seen the token
    fresh = other.restore(0, snap)
    assert fresh is not None and np.array_equal(fresh, first)  # the episode again, from its seed
    assert other.restore(0, other.snapshot(0)) is None
    assert (task.horizon, task.obs_dim, task.rows, task.discrete) == (200, 2, 1, False)
    # the env's time limit at the task's horizon is a truncation (the drivers bootstrap there); one
    # before a longer horizon ends the episode as if terminated
    for horizon, last in ((None, False), (300, True)):
        envs = GymTask(my_gym_env.make, replace(my_gym_env.spec, horizon=horizon)).make(1)
        envs.reset(0, 0)
        ends = [envs.step(0, np.zeros(1))[2] for _ in range(200)]
        assert not any(ends[:-1]) and ends[-1] == last


def test_a_host_carry_holds_what_snapshot_returns_and_reads_checkpoints_of_the_earlier_names(tmp_path):
    """The PO host driver's carry keeps each env's snapshot as it is (a Gymnasium env's token, no
    MuJoCo keys), and a checkpoint written before, with the snapshot under the earlier leaf
    names (``physics`` for the token, ``xpos``, ``velocity``), loads into it leaf for leaf."""
    from typing import NamedTuple

    from cbfrl import checkpoints

    config = po.Config(variant="guided", n_envs=2, n_steps=8, iterations=1, eval_every=1)
    carry = host_driver.init(config, GymTask(my_gym_env.make, my_gym_env.spec), jax.random.key(0))
    assert set(carry.envs) == {"token"} and carry.envs["token"].shape == (2, 1)

    class Before(NamedTuple):  # the carry's fields as earlier versions had them
        learner: object
        physics: np.ndarray
        xpos: np.ndarray
        velocity: np.ndarray
        obs: np.ndarray
        t: np.ndarray
        ret: np.ndarray
        window_first: np.ndarray
        step: np.ndarray

    token = carry.envs["token"] + 7.0
    old = Before(carry.learner, token, np.zeros((2, 0)), np.zeros(2), *carry[2:])
    keys = updates.block_keys(config, jax.random.key(0))
    checkpoints.save(tmp_path / "block-000001.npz", old, keys, 1)
    loaded, _, header = checkpoints.load(tmp_path / "block-000001.npz", carry)
    assert header["blocks_done"] == 1 and np.array_equal(loaded.envs["token"], token)
    for a, b in zip(jax.tree.leaves(loaded.learner), jax.tree.leaves(carry.learner), strict=True):
        assert np.array_equal(a, b)


class _NoLimit(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        return np.zeros(1, np.float32), {}

    def step(self, action):
        return np.zeros(1, np.float32), 0.0, False, False, {}


def test_bad_gymnasium_tasks_are_named(tmp_path):
    def train(algo, env, spec, config=None):
        return cbfrl.train(algo, env, config, spec=spec, runs=tmp_path, progress=False)

    with pytest.raises(ValueError, match="ppo needs a Box input"):
        train("ppo", "my_gym_env:make_discrete", "my_gym_env:discrete_spec")
    with pytest.raises(ValueError, match="DQN needs discrete actions"):
        train("dqn", "my_gym_env:make", "my_gym_env:spec")
    with pytest.raises(ValueError, match="is not a cbfrl SafetySpec"):
        train("dqn", "my_gym_env:make_discrete", "my_gym_env:rows")
    with pytest.raises(ValueError, match="cannot import it"):
        train("dqn", "my_gym_env:make_discrete", "my_gym_env:nothing")
    with pytest.raises(ValueError, match="Gymnasium cannot make it"):
        train("dqn", "Nope-v0", "my_gym_env:discrete_spec")
    with pytest.raises(ValueError, match="needs the spec's violation"):
        train("dqn", "CartPole-v1", f"{__name__}:empty_spec")
    with pytest.raises(ValueError, match="has no time limit"):
        _ = GymTask(_NoLimit, SafetySpec(rows=my_gym_env.rows)).horizon
    with pytest.raises(ValueError, match=r"must give A \(m, 1\)"):
        _ = GymTask(my_gym_env.make, SafetySpec(rows=lambda x, u: (np.ones(3), np.ones(3)))).rows
    with pytest.raises(ValueError, match="r_high"):
        SafetySpec(r_low=1.0, r_high=0.0)
    # a spec given as env is named as such; a lambda and an unbound object have no import path
    with pytest.raises(ValueError, match="a SafetySpec is the spec= argument"):
        train("ppo", my_gym_env.spec, "")
    with pytest.raises(ValueError, match=r"^env must .* a lambda or a nested function has no import path"):
        train("ppo", lambda: my_gym_env.make(), "my_gym_env:spec")
    with pytest.raises(ValueError, match=r"^spec must .* SafetySpec has no import path"):
        train("ppo", "my_gym_env:make", SafetySpec(rows=my_gym_env.rows))
    assert not any(tmp_path.iterdir())  # a refused start writes no run directory


def test_a_spec_object_bound_to_a_module_level_name_trains_as_its_import_path(tmp_path):
    """``spec=my_gym_env.spec`` (the object, not its path) is stored as ``my_gym_env:spec``."""
    cfg = replace(PPO, variant="penalized", iterations=2, eval_every=1)
    run = cbfrl.train("ppo", my_gym_env.make, cfg, spec=my_gym_env.spec, runs=tmp_path, progress=False)
    saved = json.loads((run.dir / "config.json").read_text())
    assert (saved["env"], saved["spec"]) == ("my_gym_env:make", "my_gym_env:spec") and len(run.rows) == 2


def empty_spec() -> SafetySpec:
    return SafetySpec()


class Countdown(gym.Env):
    """Episodes as long as their reset seed says (3 + seed % 7 steps), 1 reward a step and a cost
    on every third step: what an evaluation must count, whatever the policy does."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    made: ClassVar[list["Countdown"]] = []

    def __init__(self):
        self.seeds: list[int] = []
        Countdown.made.append(self)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.seeds.append(seed)
        self.t, self.length = 0, 3 + seed % 7
        return np.zeros(1, np.float32), {}

    def step(self, u):
        self.t += 1
        return np.array([self.t], np.float32), 1.0, self.t >= self.length, False, {"cost": float(self.t % 3 == 0)}


@pytest.mark.parametrize("variant", ["penalized", "guided"])
def test_evaluation_episodes_run_side_by_side_each_counted_once(variant):
    """The host driver's evaluation steps its episodes together and an env whose episode ended
    steps on unrecorded: the return, cost and share of costly steps are those of each env's first
    episode (unfiltered and filtered)."""
    rows = lambda state, u: (np.zeros((1, 1)), np.ones(1))  # noqa: E731 (every input safe)
    task = GymTask(Countdown, SafetySpec(rows=rows, horizon=20))
    config = replace(PPO, variant=variant, iterations=1, eval_every=1, n_steps=16, eval_episodes=4)
    assert task.rows == 1  # (its probe copy is built now)
    Countdown.made.clear()
    block = host_driver.make_block(config, task)
    assert len(Countdown.made) == config.n_envs + 4  # the training copies, then the evaluation's
    evaluation = Countdown.made[config.n_envs :]
    key = jax.random.key(0)
    _, out = block(host_driver.init(config, task, key), next(iter(updates.block_keys(config, key))))
    lengths = np.array([3 + env.seeds[0] % 7 for env in evaluation])
    assert len(set(lengths)) > 1  # episodes of different lengths
    costs = lengths // 3
    np.testing.assert_allclose(out.eval.ret, lengths.mean())
    np.testing.assert_allclose(out.eval.cost, costs.mean())
    np.testing.assert_allclose(out.eval.violation_rate, costs.sum() / lengths.sum())


def test_drawing_a_gymnasium_env_needs_no_window_and_prints_nothing():
    """A task's frames are drawn off-screen: pygame is told there is no window nor sound device,
    so SDL prints no "XDG_RUNTIME_DIR is invalid" on a machine without a session (as here)."""
    code = (
        "import numpy as np\n"
        "from cbfrl.envs.gym_task import GymTask, SafetySpec\n"
        "env = GymTask('CartPole-v1', SafetySpec(violation=lambda x: np.zeros(2))).build(render=True)\n"
        "env.reset(seed=0)\n"
        "print(env.render().shape)\n"
        "env.close()\n"
    )
    drop = ("XDG_RUNTIME_DIR", "SDL_VIDEODRIVER", "SDL_AUDIODRIVER", "DISPLAY", "WAYLAND_DISPLAY")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(400, 600, 3)" and "XDG_RUNTIME_DIR" not in out.stderr, out.stderr


def test_envs_in_their_own_processes_give_the_same_run(tmp_path):
    """``env_processes``: the copies step in processes of their own, side by side, and the run is
    the same one, byte for byte (rows and policy); a lambda cannot go to a new process and is
    named as such."""
    cfg = replace(PPO, n_envs=3)
    flags = dict(spec="my_gym_env:spec", progress=False)
    here = cbfrl.train("ppo", "my_gym_env:make", cfg, runs=tmp_path, name="here", **flags)
    apart = cbfrl.train(
        "ppo", "my_gym_env:make", replace(cfg, env_processes=True), runs=tmp_path, name="apart", **flags
    )
    for name in ("metrics.jsonl", "policy.npz"):
        assert (here.dir / name).read_bytes() == (apart.dir / name).read_bytes(), name
    task = GymTask(lambda: my_gym_env.make(), my_gym_env.spec, name="rover")
    with pytest.raises(ValueError, match="envs in processes need a Gymnasium id or module-level functions"):
        task.make(2, processes=True)
    envs = GymTask(my_gym_env.make, my_gym_env.spec).make(2, processes=True)
    assert [p.is_alive() for p in (e._process for e in envs.envs)] == [True, True]
    local = GymTask(my_gym_env.make, my_gym_env.spec).make(2)
    for e in (envs, local):
        e.reset(0, 3), e.reset(1, 4)
    u = np.array([[1.0], [-1.0]])
    (_, out, A, b), (_, want, A_want, b_want) = envs.step_all(u), local.step_all(u)
    assert A.shape == (2, 1, 1) and np.array_equal(A, A_want) and np.array_equal(b, b_want)
    assert [(o.tolist(), r, t, c) for o, r, t, c in out] == [(o.tolist(), r, t, c) for o, r, t, c in want]
    envs.close()
    assert not any(e._process.is_alive() for e in envs.envs)
    with pytest.raises(ValueError, match="env_processes is for a Gymnasium env with a spec"):
        cbfrl.train("ppo", "CartPole-v1", replace(PPO, variant="penalized", env_processes=True), runs=tmp_path)
