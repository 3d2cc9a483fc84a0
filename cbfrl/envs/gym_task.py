"""Any Gymnasium environment with a safety spec, as a task the host drivers train on.

    task = GymTask("Pendulum-v1", SafetySpec(rows=my_rows, r_low=-1500, r_high=0))
    cbfrl.train("ppo", "mypkg.tasks:make_task", po.Config(variant="guided"))
    cbfrl train ppo --env Pendulum-v1 --spec mypkg.safety:spec --safety guided

The spec is what :class:`cbfrl.wrappers.SafetyFilter` takes: ``rows(state, u_hat) → (A, b)``
for a Box input (the CBF condition linearised at the proposed input), ``violation(state) →
(n,)`` for discrete actions (safe where ≤ 0), and ``state(env)``, what those read (default: the
latest observation). The environment steps on the host, so a :class:`GymTask` is a
:class:`~cbfrl.envs.base.HostTask`: PPO trains on it with :mod:`cbfrl.algos.po.host_driver`, DQN with
:mod:`cbfrl.algos.dqn.host_driver`.

A step's cost is Safety-Gymnasium's (the sixth value of its ``step``), else ``info["cost"]``,
else the spec's ``cost(state)`` of the state reached; a step with cost > 0 is a violation (SPI;
DQN ends the episode there, as on the built-in tasks). A Gymnasium env keeps its state in
objects that cannot be saved as arrays, so a resumed run restarts the episodes that were under
way when it stopped (the learner and its replay buffer resume exactly).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from cbfrl.envs.processes import RemoteEnv, time_limit
from cbfrl.wrappers import RowsFn, StateFn, ViolationFn


@dataclass(frozen=True)
class SafetySpec:
    """What makes a Gymnasium environment a safe-RL task for cbfrl (see the module docstring)."""

    rows: RowsFn | None = None
    """Box inputs: ``(state, u_hat (d,)) → (A (m, d), b (m,))``, the CBF condition ``A u ≤ b``
    linearised at the proposed input (m fixed for the task)."""
    violation: ViolationFn | None = None
    """Discrete actions: ``state → (n,)``, each action's violation of the CBF condition (safe where ≤ 0)."""
    state: StateFn | None = None
    """``env → state`` that ``rows`` / ``violation`` / ``cost`` take (default: the latest observation)."""
    cost: Callable[[Any], float] | None = None
    """``state → cost`` of the state a step reached, for an env that reports none itself."""
    r_low: float = 0.0
    r_high: float = 1.0
    """NER's 0 and 1 (default 0 and 1: NER is the return)."""
    horizon: int | None = None
    """Steps per episode (default: the env's own time limit, ``env.spec.max_episode_steps``)."""

    def __post_init__(self):
        checks = {
            "rows": self.rows is None or callable(self.rows),
            "violation": self.violation is None or callable(self.violation),
            "state": self.state is None or callable(self.state),
            "cost": self.cost is None or callable(self.cost),
            "r_high": float(self.r_high) > float(self.r_low),
            "horizon": self.horizon is None or (isinstance(self.horizon, int) and self.horizon >= 1),
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid SafetySpec field(s) {bad} (functions, r_high > r_low, horizon ≥ 1)")


@dataclass(frozen=True, eq=False)
class GymTask:
    """A Gymnasium environment (an id for ``gym.make``, or a function of no arguments that builds
    one) with its :class:`SafetySpec`: a :class:`~cbfrl.envs.base.HostTask`."""

    env: str | Callable[[], gym.Env]
    spec: SafetySpec
    name: str = ""
    """The task's name in run records (default: the env id or the function's name)."""

    def __post_init__(self):
        if not (isinstance(self.env, str) or callable(self.env)):
            raise TypeError(f"GymTask's env must be a Gymnasium id or a function building an env, got {self.env!r}")
        if not isinstance(self.spec, SafetySpec):
            raise TypeError(f"GymTask's spec must be a cbfrl SafetySpec, got {type(self.spec).__name__}")

    @property
    def env_id(self) -> str:
        return self.name or (self.env if isinstance(self.env, str) else getattr(self.env, "__name__", "env"))

    def build(self, render: bool = False) -> gym.Env:
        """One fresh environment (an id's drawing frames with ``render``)."""
        if render:  # frames drawn off-screen: pygame needs no window and no sound device
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
            os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
        if isinstance(self.env, str):
            try:
                env = gym.make(self.env, render_mode="rgb_array") if render else gym.make(self.env)
            except gym.error.Error as e:
                raise ValueError(f"env {self.env!r}: Gymnasium cannot make it ({e})") from None
        else:
            env = self.env()
        if not isinstance(env, gym.Env):
            raise TypeError(f"task {self.env_id!r}: the env function returned a {type(env).__name__}, not a gym.Env")
        return env

    @functools.cached_property
    def _probe(self) -> GymEnvs:
        """One copy, reset, to read the task's sizes from."""
        envs = GymEnvs(self, 1)
        envs.reset(0, 0)
        return envs

    @property
    def horizon(self) -> int:
        return self._probe.horizon

    @property
    def obs_dim(self) -> int:
        return self._probe.obs_dim

    @property
    def r_low(self) -> float:
        return float(self.spec.r_low)

    @property
    def r_high(self) -> float:
        return float(self.spec.r_high)

    @property
    def discrete(self) -> bool:
        return self._probe.discrete

    @property
    def rows(self) -> int:
        """The number m of CBF rows per state (0 without ``spec.rows``)."""
        envs = self._probe
        if envs.discrete or self.spec.rows is None:
            return 0
        return envs.rows(0, np.clip(np.zeros(envs.act_dim), envs.lo, envs.hi))[0].shape[0]

    def make(self, n: int, render: bool = False, processes: bool = False) -> GymEnvs:
        """``n`` fresh copies (drawing frames with ``render``; each in its own process with
        ``processes``, see :mod:`cbfrl.envs.processes`)."""
        return GymEnvs(self, n, render, processes)


class GymEnvs:
    """``n`` copies of a :class:`GymTask`'s environment: a :class:`~cbfrl.envs.base.HostEnvs`
    (with ``violation`` and discrete actions for DQN).

    A snapshot holds a token of the copy's episode, not its state: restoring a snapshot of the
    episode under way does nothing, and any other one (the run's first block, a resumed run in
    a new process) resets the copy from the seed that episode began with and returns its first
    observation, so a run is a function of its seed."""

    def __init__(self, task: GymTask, n: int, render: bool = False, processes: bool = False):
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"need n ≥ 1 envs, got {n!r}")
        self.task, self.spec = task, task.spec
        self.remote = bool(processes)
        self.envs: list[Any]
        if self.remote:
            # (what a new process needs: the builder alone, and the spec's state function)
            bare = GymTask(task.env, SafetySpec(), task.name)
            self.envs = [RemoteEnv(bare.build, self.spec.state, render, task.env_id) for _ in range(n)]
        else:
            self.envs = [task.build(render) for _ in range(n)]
        env = self.envs[0]
        obs_space, space = env.observation_space, env.action_space
        if not isinstance(obs_space, gym.spaces.Box):
            raise TypeError(f"task {task.env_id!r}: cbfrl needs a Box observation space, got {obs_space}")
        self.obs_dim = int(np.prod(obs_space.shape))
        self.discrete = isinstance(space, gym.spaces.Discrete)
        if self.discrete:
            self.n_actions, self.act_dim = int(space.n), 0
            self.lo = self.hi = np.zeros(0)
            if self.spec.violation is None and self.spec.rows is not None:
                raise ValueError(f"task {task.env_id!r} has discrete actions: its spec needs violation, not rows")
        elif isinstance(space, gym.spaces.Box) and len(space.shape) == 1:
            self.act_dim, self.n_actions = int(space.shape[0]), 0
            self.lo, self.hi = space.low.astype(np.float64), space.high.astype(np.float64)
            if not (np.isfinite(self.lo).all() and np.isfinite(self.hi).all()):
                raise ValueError(f"task {task.env_id!r}: its action box must be finite, got {space}")
            if self.spec.rows is None and self.spec.violation is not None:
                raise ValueError(f"task {task.env_id!r} has a Box input: its spec needs rows, not violation")
            self._dtype = space.dtype
        else:
            raise TypeError(f"task {task.env_id!r}: cbfrl trains on a Discrete or 1-D Box action space, got {space}")
        horizon = self.spec.horizon or time_limit(env)
        if not horizon:
            raise ValueError(f"task {task.env_id!r}: the env has no time limit; give SafetySpec(horizon=...)")
        self.horizon: int = int(horizon)
        self._obs: list[Any] = [None] * n
        self._t = [0] * n  # steps since the copy's reset
        # tokens of the episodes under way: the reset seed and this instance's count of resets, so
        # that a copy in another instance (the run's first block; a resumed process) restarts the
        # episode from the same seed, and a run is a function of its seed
        self._count = 0
        self._tokens = np.full(n, -1.0)

    def __len__(self) -> int:
        return len(self.envs)

    def _state(self, i: int) -> Any:
        if self._obs[i] is None:
            raise RuntimeError(f"copy {i} was stepped before its reset")
        if self.spec.state is None:
            return np.asarray(self._obs[i])
        # (a copy in its own process sent the state read after its last reset or step)
        return self.envs[i].state if self.remote else self.spec.state(self.envs[i])

    def _flat(self, obs) -> np.ndarray:
        return np.asarray(obs, np.float32).reshape(self.obs_dim)

    def reset(self, i: int, seed: int) -> np.ndarray:
        obs, _ = self.envs[i].reset(seed=int(seed))
        self._obs[i], self._t[i] = obs, 0
        self._count += 1
        self._tokens[i] = float(int(seed) % 2**31 + (self._count % 2**21) * 2**31)  # (exact in float64)
        return self._flat(obs)

    def rows(self, i: int, u_hat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.spec.rows is None:
            raise ValueError(f"task {self.task.env_id!r}: its spec has no rows")
        x = self._state(i)
        A, b = self.spec.rows(x, np.asarray(u_hat, np.float64))
        A, b = np.asarray(A, np.float64), np.asarray(b, np.float64)
        if A.ndim != 2 or A.shape[1] != self.act_dim or b.shape != (A.shape[0],):
            raise ValueError(f"the spec's rows must give A (m, {self.act_dim}) and b (m,), got {A.shape} and {b.shape}")
        if np.isnan(A).any() or np.isnan(b).any() or not np.isfinite(A).all() or np.isneginf(b).any():
            raise ValueError(f"the spec's rows returned NaN or inf at state {x!r}: A {A.tolist()}, b {b.tolist()}")
        return A, b

    def violation(self, i: int) -> np.ndarray:
        """Each action's violation at copy i's state (safe where ≤ 0); zeros without a spec."""
        if self.spec.violation is None:
            return np.zeros(self.n_actions)
        x = self._state(i)
        v = np.asarray(self.spec.violation(x), np.float64)
        if v.shape != (self.n_actions,) or np.isnan(v).any():
            raise ValueError(f"the spec's violation must give {self.n_actions} numbers at state {x!r}, got {v!r}")
        return v

    def step(self, i: int, u) -> tuple[np.ndarray, float, bool, float]:
        """``(observation, reward, terminated, cost)``. The drivers end an episode at the task's
        horizon themselves (a truncation, bootstrapped); one the env truncates before it ends as
        if terminated."""
        return self._outcome(i, self.envs[i].step(self._action(u)))

    def _action(self, u):
        return int(u) if self.discrete else np.asarray(u, self._dtype)

    def _outcome(self, i: int, out) -> tuple[np.ndarray, float, bool, float]:
        if len(out) == 6:  # Safety-Gymnasium: (obs, reward, cost, terminated, truncated, info)
            obs, reward, cost, terminated, truncated, _ = out
        else:
            obs, reward, terminated, truncated, info = out
            cost = info.get("cost") if isinstance(info, dict) else None
        self._obs[i] = obs
        self._t[i] += 1
        early = truncated and self._t[i] < self.horizon
        if cost is None:
            cost = self.spec.cost(self._state(i)) if self.spec.cost is not None else 0.0
        return self._flat(obs), float(reward), bool(terminated or early), float(cost)

    def step_all(
        self,
        u_hat: np.ndarray,
        choose: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        rows: bool = True,
    ) -> tuple[np.ndarray, list[tuple[np.ndarray, float, bool, float]], np.ndarray, np.ndarray]:
        """Every copy's rows at its clipped proposal, then each stepped at that proposal or at
        ``choose(A, b)`` (``rows=False``: each at its proposal, no rows)."""
        clipped = np.clip(np.asarray(u_hat, np.float64), self.lo, self.hi)
        if not rows:
            n = len(self)
            return (
                clipped,
                self._step_each(clipped),
                np.zeros((n, 0, self.act_dim)),
                np.zeros((n, 0)),
            )
        linear = [self.rows(i, clipped[i]) for i in range(len(self))]
        A, b = np.stack([r[0] for r in linear]), np.stack([r[1] for r in linear])
        u = clipped if choose is None else np.asarray(choose(A, b), np.float64)
        return u, self._step_each(u), A, b

    def _step_each(self, u: np.ndarray) -> list[tuple[np.ndarray, float, bool, float]]:
        """Every copy stepped; copies in processes side by side (every action sent, then every
        result read)."""
        if not self.remote:
            return [self.step(i, u[i]) for i in range(len(self))]
        for i, env in enumerate(self.envs):
            env.step_async(self._action(u[i]))
        return [self._outcome(i, env.step_wait()) for i, env in enumerate(self.envs)]

    def close(self) -> None:
        """Close every copy (and end the processes of copies in processes)."""
        for env in self.envs:
            env.close()

    def snapshot(self, i: int) -> dict[str, np.ndarray]:
        """``{"token": (1,)}``, the token of copy i's episode (a Gymnasium env's own state is not
        arrays)."""
        return {"token": self._tokens[i : i + 1].copy()}

    def restore(self, i: int, snap: dict[str, np.ndarray]) -> np.ndarray | None:
        """None when copy i is in the snapshot's episode; otherwise the copy is reset from the
        seed that episode began with (the token's) and its first observation returned."""
        token = np.asarray(snap["token"], np.float64).reshape(-1)
        if token.size == 1 and token[0] == self._tokens[i] and self._obs[i] is not None:
            return None
        return self.reset(i, int(token[0]) % 2**31 if token.size == 1 and token[0] >= 0 else 0)

    def render(self, i: int) -> np.ndarray:
        frame = self.envs[i].render()
        if frame is None:
            raise ValueError(f"task {self.task.env_id!r} cannot be drawn: build its env with render_mode='rgb_array'")
        return np.asarray(frame, np.uint8)
