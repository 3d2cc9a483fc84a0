"""SafetyFilter: what the base env receives, under Box and Discrete actions and vector envs."""

import warnings

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cbfrl import _native, barriers
from cbfrl.envs import control
from cbfrl.wrappers import SafetyFilter


class Recorder(gym.Wrapper):
    """Records the action its base env received."""

    def __init__(self, env):
        super().__init__(env)
        self.received = []

    def step(self, action):
        self.received.append(np.array(action))
        return self.env.step(action)


def run(env, episodes, seed=0):
    env.action_space.seed(seed)
    infos, costs = [], 0.0
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        done = False
        while not done:
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
            infos.append(info)
            costs += info["cost"]
            done = terminated or truncated
    return infos, costs


def test_box_actions_are_projected_and_the_base_env_receives_the_projection():
    base = Recorder(control.ControlEnv("CartPole-v1", continuous=True))
    env = SafetyFilter(base)
    infos, costs = run(env, 5)
    received = np.array(base.received)[:, 0]
    proposed = np.array([i["proposed_action"][0] for i in infos])
    corrections = np.array([i["correction"] for i in infos])
    np.testing.assert_allclose(np.abs(received - np.clip(proposed, -10, 10)), corrections, atol=1e-5)
    assert all(i["clipped"] == 0.0 for i in infos)  # the agent samples inside the box
    assert np.all(np.abs(received) <= 10.0 + 1e-6)
    assert corrections.max() > 1.0  # the filter did change actions
    # under the exact model a violation can only follow an infeasible projection
    infeasible = sum(not i["feasible"] for i in infos)
    assert costs <= infeasible
    # the same random agent without the filter violates in every episode
    _, raw_costs = run(control.ControlEnv("CartPole-v1", continuous=True), 5)
    assert raw_costs == 5
    assert len(infos) > 5 * 100


def test_discrete_actions_pass_when_safe_and_are_replaced_when_not():
    base = Recorder(control.ControlEnv("CartPole-v1"))
    env = SafetyFilter(base)
    infos, costs = run(env, 5)
    received = np.array(base.received)
    proposed = np.array([i["proposed_action"] for i in infos])
    changed = received != proposed
    np.testing.assert_array_equal(changed, [i["correction"] == 1.0 for i in infos])
    assert changed.any() and not changed.all()
    assert all(i["violation"] <= 0 for i in infos if i["feasible"])
    assert costs <= sum(not i["feasible"] for i in infos)


def test_under_a_vector_env():
    envs = gym.vector.SyncVectorEnv([lambda: SafetyFilter(control.ControlEnv("Acrobot-v1", continuous=True))] * 2)
    envs.reset(seed=0)
    for _ in range(20):
        _, _, _, _, info = envs.step(envs.action_space.sample())
    assert info["correction"].shape == (2,) and info["feasible"].dtype == bool and "cost" in info
    envs.close()


class SingleIntegrator(gym.Env):
    """x' = x + 0.1 u in the plane, observation = state; no safety spec of its own."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.zeros(2)
        return self.x.copy(), {}

    def step(self, u):
        self.x = self.x + 0.1 * np.asarray(u)
        return self.x.copy(), 0.0, False, False, {"cost": float(np.any(np.abs(self.x) > 0.5))}


def test_user_supplied_rows_from_a_barrier_and_model():
    """|x_i| ≤ 0.5 with the discrete-time rows of cbfrl.barriers: pushing outwards is stopped."""
    model = barriers.DiscreteAffine(F=lambda x: x, G=lambda x: 0.1 * jnp.eye(2))

    def h(x):
        return jnp.concatenate([0.5 - x, 0.5 + x])

    rows_fn = jax.jit(lambda x: barriers.cbf_rows(h, model, x, gamma=0.5))
    env = Recorder(SingleIntegrator())
    filt = SafetyFilter(env, rows=lambda x, u: tuple(np.asarray(r) for r in rows_fn(jnp.asarray(x))))
    filt.reset(seed=0)
    for _ in range(50):
        _, _, _, _, info = filt.step(np.array([1.0, -1.0]))
        assert info["cost"] == 0.0 and info["feasible"]
    np.testing.assert_allclose(env.unwrapped.x, [0.5, -0.5], atol=1e-6)  # approaches the edge, never past
    assert info["correction"] > 0


def test_clear_errors():
    multi = SingleIntegrator()
    multi.action_space = gym.spaces.MultiDiscrete([2, 3])
    with pytest.raises(TypeError, match="Box and Discrete"):
        SafetyFilter(multi)
    image = SingleIntegrator()
    image.action_space = gym.spaces.Box(-1, 1, (2, 2))
    with pytest.raises(TypeError, match="1-D float Box"):
        SafetyFilter(image)
    env = SingleIntegrator()
    with pytest.raises(ValueError, match="rows"):
        SafetyFilter(env)
    bad = SafetyFilter(SingleIntegrator(), rows=lambda x, u: (np.ones((1, 3)), np.ones(1)))
    bad.reset()
    with pytest.raises(ValueError, match="rows must give"):
        bad.step(np.zeros(2))
    ok = SafetyFilter(SingleIntegrator(), rows=lambda x, u: (np.ones((1, 2)), np.ones(1)))
    with pytest.raises(RuntimeError, match="reset"):
        ok.step(np.zeros(2))
    ok.reset()
    with pytest.raises(ValueError, match="shape"):
        ok.step(np.zeros(3))
    with pytest.raises(ValueError, match="violation"):
        SafetyFilter(gym.make("CartPole-v1"))


DT = 0.1


class DoubleIntegrator(gym.Env):
    """A point mass in the plane, ``p' = p + v dt + ½ u dt²``, ``v' = v + u dt``, |u_i| ≤ 1; the
    cost is 1 outside the box |p_i| ≤ 1."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.zeros(4)
        return self.x.copy(), {}

    def step(self, u):
        p, v = self.x[:2], self.x[2:]
        self.x = np.concatenate([p + v * DT + 0.5 * np.asarray(u) * DT**2, v + np.asarray(u) * DT])
        return self.x.copy(), 0.0, False, False, {"cost": float(np.any(np.abs(self.x[:2]) > 1.0))}


def braking_rows():
    """The discrete-time rows of the braking-distance barrier ``1 ∓ (p + v|v|/2)`` (the box kept
    with room to stop at full braking), linearised at the proposal: h is not affine in u."""

    def h(x):
        brake = x[2:] * jnp.abs(x[2:]) / 2
        return jnp.concatenate([1 - x[:2] - brake, 1 + x[:2] + brake])

    F = lambda x: jnp.concatenate([x[:2] + x[2:] * DT, x[2:]])  # noqa: E731
    G = lambda x: jnp.concatenate([0.5 * DT**2 * jnp.eye(2), DT * jnp.eye(2)])  # noqa: E731
    with jax.enable_x64(True):
        fn = jax.jit(lambda x, u: barriers.cbf_rows(h, barriers.DiscreteAffine(F, G), x, gamma=0.3, u_nom=u))

    def rows(x, u):
        with jax.enable_x64(True):
            return tuple(np.asarray(r) for r in fn(jnp.asarray(x), jnp.asarray(u)))

    return rows


def steps_outside(env, n, seed=0):
    env.action_space.seed(seed)
    env.reset(seed=seed)
    out = 0
    for _ in range(n):
        env.step(env.action_space.sample())
        out += np.max(np.abs(env.unwrapped.x[:2])) > 1.0
    return out


def test_rows_that_are_not_affine_in_u_hold_where_the_action_lands():
    """A random agent leaves the box in most steps; the rows linearised once at its proposal let
    it out in some; re-linearised at the filtered action (the default), never."""
    rows = braking_rows()
    n = 3000
    assert steps_outside(DoubleIntegrator(), n) > n // 2
    assert steps_outside(SafetyFilter(DoubleIntegrator(), rows=rows, refine=0), n) > 0
    assert steps_outside(SafetyFilter(DoubleIntegrator(), rows=rows), n) == 0


class SafetyGymnasiumStandIn(SingleIntegrator):
    """Safety-Gymnasium's step: ``(obs, reward, cost, terminated, truncated, info)``."""

    def step(self, u):
        obs, reward, terminated, truncated, info = super().step(u)
        return obs, reward, info.pop("cost"), terminated, truncated, info


def test_safety_gymnasium_steps_keep_their_cost():
    model = barriers.DiscreteAffine(F=lambda x: x, G=lambda x: 0.1 * jnp.eye(2))
    rows_fn = jax.jit(lambda x: barriers.cbf_rows(lambda x: jnp.concatenate([0.5 - x, 0.5 + x]), model, x, gamma=0.5))

    def rows(x, u):
        return tuple(np.asarray(r) for r in rows_fn(jnp.asarray(x)))

    raw = SafetyGymnasiumStandIn()
    raw.reset(seed=0)
    for _ in range(10):
        *_, cost, _, _, info = raw.step(np.array([1.0, 1.0]))
    assert cost == 1.0 and "cost" not in info  # unfiltered, it leaves the box
    env = SafetyFilter(SafetyGymnasiumStandIn(), rows=rows)
    env.reset(seed=0)
    for _ in range(10):
        out = env.step(np.array([1.0, 1.0]))
        assert len(out) == 6
        _, _, cost, _, _, info = out
        assert cost == 0.0 and info["cost"] == 0.0 and info["feasible"]
    assert info["correction"] > 0


def test_clipping_is_not_a_correction_and_bad_rows_are_named():
    """An action outside the box is clipped (``clipped``); ``correction`` is the filter's own part."""
    free = SafetyFilter(SingleIntegrator(), rows=lambda x, u: (np.zeros((1, 2)), np.ones(1)))
    free.reset()
    *_, info = free.step(np.array([3.0, 0.0]))
    assert info["clipped"] == pytest.approx(2.0) and info["correction"] == 0.0
    nan = SafetyFilter(SingleIntegrator(), rows=lambda x, u: (np.full((1, 2), np.nan), np.ones(1)))
    nan.reset()
    with pytest.raises(ValueError, match="rows function returned NaN"):
        nan.step(np.zeros(2))
    with pytest.raises(ValueError, match="refine"):
        SafetyFilter(SingleIntegrator(), rows=lambda x, u: (np.ones((1, 2)), np.ones(1)), refine=-1)


def filtered_steps(table, dtype):
    """SafetyFilter on SingleIntegrator with a float ``dtype`` action box, the k-th step's rows
    ``table[k]``: the executed actions and the records."""
    env = SingleIntegrator()
    env.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype)
    step = [0]
    filt = SafetyFilter(env, rows=lambda x, u: table[step[0]])
    filt.reset(seed=0)
    out = []
    for k in range(len(table)):
        step[0] = k
        u = filt.action(np.random.default_rng(k).uniform(-2, 2, size=2))
        out.append((u, dict(filt._record)))
    return out


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.float16])
def test_the_one_call_record_equals_the_general_paths(dtype, monkeypatch):
    """The filter's step on the host in one kernel call gives the same action and record as the
    general path (cbfrl.project, the record computed in Python), feasible and empty sets alike."""
    rng = np.random.default_rng(0)
    table = [(rng.normal(size=(3, 2)), rng.uniform(-0.3, 1.0, size=3)) for _ in range(60)]
    table.append((np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([-0.5, -0.5])))  # x ≤ −½ and x ≥ ½
    fast = filtered_steps(table, dtype)
    monkeypatch.setattr(_native, "one", lambda: None)
    slow = filtered_steps(table, dtype)
    assert not fast[-1][1]["feasible"]
    tol = 1e-9 if dtype == np.float64 else 1e-6 if dtype == np.float32 else 2e-3
    for (u_fast, fast_info), (u_slow, slow_info) in zip(fast, slow, strict=True):
        assert u_fast.dtype == dtype
        np.testing.assert_allclose(u_fast, u_slow, atol=tol)
        assert fast_info["feasible"] == slow_info["feasible"]
        for key in ("correction", "clipped", "violation"):
            assert fast_info[key] == pytest.approx(slow_info[key], abs=tol), key


def test_gymnasiums_env_checker_and_spec_rebuild_a_filtered_env():
    """``check_env`` accepts a filtered registered env, and ``gym.make(env.spec)`` rebuilds the
    filter with its arguments: the same proposals give the same executed actions."""
    from gymnasium.utils.env_checker import check_env

    def rows(state, u):  # the torque at most 0.5
        return np.ones((1, 1)), np.array([0.5])

    env = SafetyFilter(gym.make("Pendulum-v1"), rows=rows)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (its advice on wrapped envs and the action space's range)
        check_env(env, skip_render_check=True)
    again = gym.make(env.spec)
    assert isinstance(again, SafetyFilter) and env.spec.additional_wrappers[-1].kwargs["rows"] is rows
    for e in (env, again):
        e.reset(seed=3)
    for u in (1.7, -0.3, 0.9):
        for e in (env, again):
            e.step(np.array([u], np.float32))
        assert env._record == again._record and env._record["proposed_action"][0] == np.float32(u)
