"""One filter behind training, ``cbfrl eval`` and ``SafetyFilter``: the same refinement and margin
on a host task (a user's Gymnasium env), recorded in ``policy.npz`` and deployed as trained.

The env: a rover whose thrust is cubic in the throttle, ``v' = v + (u³ − drag·v) dt``, with the
speed barrier ``h = v_max − v``. The one-step CBF condition ``h(x') ≥ (1 − γ) h(x)`` is then
``dt·u³ ≤ γ (v_max − v) + drag·v·dt``, convex in u: its rows linearised at the proposal let the
input through by the tangent's error, and each re-linearisation where the input lands shrinks that
error (Newton's step on u³ = const)."""

from __future__ import annotations

from dataclasses import replace
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest

import cbfrl
from cbfrl.algos import po
from cbfrl.envs.gym_task import SafetySpec
from cbfrl.policies import save_policy
from cbfrl.wrappers import SafetyFilter

DT, DRAG, V_MAX, GAMMA, HORIZON = 0.1, 0.5, 0.2, 0.5, 200


class CubicRover(gym.Env):
    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self):
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)
        self.v = 0.0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.v = float(self.np_random.uniform(-0.1, 0.1))
        return np.array([self.v]), {}

    def step(self, action):
        u = float(np.clip(action[0], -1.0, 1.0))
        self.v += (u**3 - DRAG * self.v) * DT
        return np.array([self.v]), self.v * DT, False, False, {"cost": float(self.v > V_MAX)}


def make() -> gym.Env:
    return gym.wrappers.TimeLimit(CubicRover(), HORIZON)


def condition(v: float, u: float) -> float:
    """The CBF condition's violation at (v, u): ``dt·u³ − γ (v_max − v) − drag·v·dt`` (≤ 0 holds)."""
    return DT * u**3 - GAMMA * (V_MAX - v) - DRAG * v * DT


def rows(obs: np.ndarray, u_hat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The condition linearised at u₀: ``3 dt u₀² u ≤ γ (v_max − v) + drag·v·dt + 2 dt u₀³``."""
    v, u0 = float(obs[0]), float(u_hat[0])
    return np.array([[3 * DT * u0**2]]), np.array([GAMMA * (V_MAX - v) + DRAG * v * DT + 2 * DT * u0**3])


spec = SafetySpec(rows=rows, r_low=0.0, r_high=V_MAX * DT * HORIZON)


def test_safety_filter_holds_the_cubic_condition_where_the_action_lands():
    """Full throttle at every step: without refinement the tangent's error breaks the condition
    and the speed limit; refined, the condition holds to rounding where the action lands, and
    ``info["violation"]`` reports it there; the margin keeps that much room."""
    worst, reported, over = {}, {}, {}
    for refine, margin in [(0, 0.0), (5, 0.0), (5, 1e-3)]:
        env = SafetyFilter(make(), rows=rows, refine=refine, margin=margin)
        obs, _ = env.reset(seed=0)
        worst[refine, margin], reported[refine, margin], over[refine, margin] = -np.inf, -np.inf, 0
        for _ in range(100):
            v = float(obs[0])
            obs, _, _, _, info = env.step(np.array([1.0]))
            u = float(env.unwrapped.v - v + DRAG * v * DT) / DT  # u³ from the step
            worst[refine, margin] = max(worst[refine, margin], DT * u - GAMMA * (V_MAX - v) - DRAG * v * DT)
            reported[refine, margin] = max(reported[refine, margin], info["violation"])
            over[refine, margin] += info["cost"] > 0
    assert worst[0, 0.0] > 1e-3 and over[0, 0.0] > 0  # the tangent at the proposal lets it through
    # refined it rides the boundary, the condition 0 to rounding (and v = v_max to rounding, so
    # some steps count as over: what the margin is for)
    assert abs(worst[5, 0.0]) < 1e-12
    assert abs(reported[5, 0.0] - worst[5, 0.0]) < 1e-12
    assert -1e-3 - 1e-12 < worst[5, 1e-3] < -1e-3 + 1e-12 and abs(reported[5, 1e-3] - worst[5, 1e-3]) < 1e-12
    assert over[5, 1e-3] == 0
    with pytest.raises(ValueError, match="margin must be a finite number ≥ 0"):
        SafetyFilter(make(), rows=rows, margin=-1.0)


CONFIG = po.Config(
    shield=True, iterations=2, eval_every=1, n_envs=2, n_steps=200, hidden=(16,), eval_episodes=2, log_std_init=0.0
)


def test_training_and_eval_on_a_host_task_refine_as_the_filter_does(tmp_path):
    """The host driver's filter re-linearises where the input lands (``filter_refine``), as the
    JAX driver's and ``SafetyFilter`` do: with it no training step goes over the limit, without
    it some do; ``policy.npz`` records it and ``cbfrl eval`` deploys it unless told otherwise."""
    me = f"{__name__}:make", f"{__name__}:spec"
    plain = cbfrl.train("ppo", me[0], CONFIG, spec=me[1], runs=tmp_path, name="plain", progress=False)
    refined_cfg = po.Config(**{**CONFIG.__dict__, "filter_refine": 5})
    refined = cbfrl.train("ppo", me[0], refined_cfg, spec=me[1], runs=tmp_path, name="refined", progress=False)
    assert sum(r["cost"] for r in plain.rows) > 0
    assert sum(r["cost"] for r in refined.rows) == 0 and all(r["eval_cost"] == 0 for r in refined.rows)
    policy = cbfrl.load_policy(refined.dir)
    assert policy.info["refine"] == 5 and policy.info["filter"]
    # (a short run's mean stays far from the limit: the run's filter is tried on a policy that
    # proposes full throttle everywhere, written into the run's policy.npz)
    full = [{"w": np.zeros((1, 1), np.float32), "b": np.full(1, 5.0, np.float32)}]
    save_policy(refined.dir / "policy.npz", replace(policy, net=full, guide=None))
    as_trained = cbfrl.evaluate.evaluate(refined.dir, episodes=3)
    told = cbfrl.evaluate.evaluate(refined.dir, episodes=3, refine=0)
    assert sum(as_trained.costs) == 0 and as_trained.corrections > 0
    assert sum(told.costs) > 0  # rows at the proposal alone: the tangent's error goes over
    with pytest.raises(ValueError, match="refine must be an int ≥ 0"):
        cbfrl.evaluate.evaluate(refined.dir, refine=-1)
