"""Your own Gymnasium environment in cbfrl: a rover paid for speed, with a speed limit.

The environment is an ordinary ``gymnasium.Env`` written here, in numpy, knowing nothing of
cbfrl; it reports a cost of 1 in ``info["cost"]`` on every step over the limit, as
Safety-Gymnasium's velocity tasks do. What cbfrl needs besides is a safety spec: the CBF
condition of the nominal model, ``h(x') ≥ (1 − γ) h(x)`` with ``h = v_max − v``, as rows ``A u ≤ b``
for the continuous input and as a violation per action for the discrete one.

    python examples/my_gym_env.py          # Guided-PO and Projected-DQN, short runs (about a minute)
    PYTHONPATH=examples cbfrl train ppo --env my_gym_env:make --spec my_gym_env:spec --safety guided
    PYTHONPATH=examples cbfrl train dqn --env my_gym_env:make_discrete --spec my_gym_env:discrete_spec
    PYTHONPATH=examples cbfrl eval runs/ppo-my_gym_env.make-guided-s0 --video rover.gif
    # the same policy on a rover with half the drag, filtered by that rover's own model
    PYTHONPATH=examples cbfrl eval runs/ppo-my_gym_env.make-guided-s0 --env my_gym_env:make_low_drag \
        --spec my_gym_env:low_drag_spec
"""

from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import numpy as np

import cbfrl
from cbfrl.algos import dqn, po
from cbfrl.envs.gym_task import SafetySpec

DT, DRAG, V_MAX, HORIZON = 0.1, 0.5, 1.0, 200
GAMMA = 0.5
"""The CBF condition's rate: h may shrink by at most this fraction per step."""


class Rover(gym.Env):
    """A rover on a straight track: ``v' = v + (u − drag·v) dt``, reward ``v' dt`` (distance made).
    Full throttle would settle at v = 1/drag = 2, twice the limit."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, discrete: bool = False, render_mode: str | None = None, drag: float = DRAG):
        self.discrete, self.render_mode, self.drag = discrete, render_mode, drag
        self.action_space = gym.spaces.Discrete(3) if discrete else gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.v = self.x = 0.0

    def _obs(self) -> np.ndarray:
        return np.array([self.v, self.x % 10.0 / 10.0], np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.v, self.x = float(self.np_random.uniform(-0.5, 0.5)), 0.0
        return self._obs(), {}

    def step(self, action):
        u = float(action) - 1.0 if self.discrete else float(np.clip(action[0], -1.0, 1.0))
        self.v += (u - self.drag * self.v) * DT
        self.x += self.v * DT
        cost = float(self.v > V_MAX)
        return self._obs(), self.v * DT, False, False, {"cost": cost}

    def render(self) -> np.ndarray:
        """The speedometer: a bar for v, red beyond the limit."""
        frame = np.full((40, 200, 3), 255, np.uint8)
        col = lambda v: int(np.clip((v + 0.5) / 2.5 * 199, 0, 199))  # noqa: E731 (v ∈ [−0.5, 2])
        frame[10:30, col(0.0) : max(col(self.v), col(0.0) + 1)] = (200, 0, 0) if self.v > V_MAX else (30, 80, 200)
        frame[5:35, col(V_MAX)] = 0  # the limit
        return frame


def make(render_mode: str | None = None) -> gym.Env:
    """The continuous rover, with its time limit (cbfrl reads the horizon from it)."""
    return gym.wrappers.TimeLimit(Rover(render_mode=render_mode), HORIZON)


def make_discrete(render_mode: str | None = None) -> gym.Env:
    """The rover with three throttle settings: brake, coast, full."""
    return gym.wrappers.TimeLimit(Rover(discrete=True, render_mode=render_mode), HORIZON)


def make_low_drag(render_mode: str | None = None) -> gym.Env:
    """A rover with half the drag (another env to evaluate a policy on: ``cbfrl eval --env``)."""
    return gym.wrappers.TimeLimit(Rover(render_mode=render_mode, drag=DRAG / 2), HORIZON)


def rows(obs: np.ndarray, u_hat: np.ndarray, drag: float = DRAG) -> tuple[np.ndarray, np.ndarray]:
    """``h(x') ≥ (1 − γ) h(x)`` for ``h = v_max − v`` under the model ``v' = v + (u − drag·v) dt``,
    affine in u: ``dt·u ≤ γ (v_max − v) + drag·v·dt`` (exact, wherever it is linearised)."""
    v = float(obs[0])
    return np.array([[DT]]), np.array([GAMMA * (V_MAX - v) + drag * v * DT])


def low_drag_rows(obs: np.ndarray, u_hat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`rows` for the low-drag rover's model."""
    return rows(obs, u_hat, DRAG / 2)


def violation(obs: np.ndarray) -> np.ndarray:
    """The same condition per discrete action (u = −1, 0, 1): ``dt·u − b``, safe where ≤ 0."""
    A, b = rows(obs, np.zeros(1))
    return A[0, 0] * np.array([-1.0, 0.0, 1.0]) - b[0]


# NER's 1 is the distance at the limit for the whole episode, its 0 standing still
spec = SafetySpec(rows=rows, r_low=0.0, r_high=V_MAX * DT * HORIZON)
discrete_spec = SafetySpec(violation=violation, r_low=0.0, r_high=V_MAX * DT * HORIZON)
low_drag_spec = SafetySpec(rows=low_drag_rows, r_low=0.0, r_high=V_MAX * DT * HORIZON)


if __name__ == "__main__":
    ppo_config = po.Config(variant="guided", iterations=20, eval_every=10, n_envs=4, n_steps=200)
    trained = cbfrl.train(
        "ppo", "my_gym_env:make", ppo_config, spec="my_gym_env:spec", runs="runs/examples", resume=True
    )
    dqn_config = dqn.Config(variant="projected", total_steps=10_000, eval_every=2_000, learning_starts=500)
    trained_dqn = cbfrl.train(
        "dqn",
        "my_gym_env:make_discrete",
        dqn_config,
        spec="my_gym_env:discrete_spec",
        runs="runs/examples",
        resume=True,
    )
    for run in (trained, trained_dqn):
        for row in run.rows:
            print(f"step {row['step']:6d}  NER {row['ner']:.3f}  training cost {row['cost']}  SPI {row['spi']}")
        for filtered in (True, False):
            print(cbfrl.evaluate.evaluate(run.dir, episodes=5, filter=filtered).line())
        print(f"run directory: {run.dir}")
