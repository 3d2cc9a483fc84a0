"""A CBF safety filter for any agent: a Gymnasium wrapper that projects each action onto the safe set.

    env = SafetyFilter(ControlEnv("CartPole-v1", continuous=True))   # the env provides its spec
    env = SafetyFilter(env, rows=my_rows, state=my_state)            # or bring your own

The agent keeps its own loop; the base env only ever receives the filtered action, and ``info``
says what the filter did, so Stable-Baselines3, CleanRL or a hand-written loop need no change.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from cbfrl.projection import project

RowsFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
ViolationFn = Callable[[np.ndarray], np.ndarray]
StateFn = Callable[[gym.Env], np.ndarray]


class SafetyFilter(gym.ActionWrapper):
    """Replace the agent's action by the nearest safe one before the base env sees it.

    * ``Box`` actions: ``u = argmin ‖u − û‖² s.t. A(x) u ≤ b(x), low ≤ u ≤ high`` (eq 6, 43) by
      :func:`cbfrl.project`, with the rows from ``rows(x)``; an empty set gives the least-violation
      point in the box (``feasible=False``).
    * ``Discrete`` actions: ``violation(x)`` per action (≤ 0 is safe, e.g. the one-step CBF
      condition); a safe action passes unchanged, an unsafe one is replaced by the safe action with
      the widest margin, and with no safe action by the least unsafe one (``feasible=False``).

    Args:
      env: the environment to filter.
      rows: ``state → (A (k, d), b (k,))`` for Box actions.
      violation: ``state → (n,)`` for Discrete actions.
      state: ``env → state`` that ``rows`` / ``violation`` take.
      Any of the three left out is taken from ``env.unwrapped`` when it provides ``safety_rows``,
      ``action_violation`` or ``safety_state`` (as :class:`cbfrl.envs.control.ControlEnv` does);
      without ``safety_state``, the state is the latest observation.

    ``info`` gains ``correction`` (‖u − û‖, or 1.0 when a discrete action was replaced),
    ``violation`` (the model's largest row violation of the executed action, ≤ 0 when safe),
    ``feasible``, ``proposed_action`` and ``cost`` (the base env's ``info["cost"]``, else 0.0).
    """

    def __init__(
        self,
        env: gym.Env,
        rows: RowsFn | None = None,
        violation: ViolationFn | None = None,
        state: StateFn | None = None,
    ):
        super().__init__(env)
        space = env.action_space
        base = env.unwrapped
        if isinstance(space, gym.spaces.Box):
            if len(space.shape) != 1 or not np.issubdtype(space.dtype, np.floating):
                raise TypeError(f"SafetyFilter needs a 1-D float Box action space, got {space}")
            rows = rows or getattr(base, "safety_rows", None)
            if rows is None:
                raise ValueError("Box actions need rows=state → (A, b), or an env with safety_rows()")
        elif isinstance(space, gym.spaces.Discrete):
            violation = violation or getattr(base, "action_violation", None)
            if violation is None:
                raise ValueError("Discrete actions need violation=state → (n,), or an env with action_violation()")
        else:
            raise TypeError(f"SafetyFilter supports Box and Discrete action spaces, got {type(space).__name__}")
        if state is None and hasattr(base, "safety_state"):
            state = lambda e: e.unwrapped.safety_state()  # noqa: E731
        self._rows, self._violation, self._state_fn = rows, violation, state
        self._obs: np.ndarray | None = None
        self._record: dict[str, Any] = {}

    def _state(self) -> np.ndarray:
        if self._state_fn is not None:
            return np.asarray(self._state_fn(self.env))
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        return np.asarray(self._obs)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        return obs, info

    def action(self, action):
        x = self._state()
        space = self.action_space
        if isinstance(space, gym.spaces.Box):
            u_hat = np.asarray(action, dtype=np.float64)
            if u_hat.shape != space.shape:
                raise ValueError(f"action must have shape {space.shape}, got {u_hat.shape}")
            A, b = (np.asarray(z, dtype=np.float64) for z in self._rows(x))
            d = space.shape[0]
            if A.ndim != 2 or A.shape[1] != d or b.shape != (A.shape[0],):
                raise ValueError(f"rows must give A (k, {d}) and b (k,), got {A.shape} and {b.shape}")
            # The action is handed over in the space's dtype: tighten each row by what rounding u to
            # that dtype can cost, so a policy riding the boundary (h = 0) is not pushed past it
            scale = max(1.0, float(np.abs(space.low).max()), float(np.abs(space.high).max()))
            slack = np.abs(A).sum(axis=1) * np.finfo(space.dtype).eps * scale if space.dtype != np.float64 else 0.0
            res = project(u_hat, A, b - slack, space.low.astype(np.float64), space.high.astype(np.float64))
            u = np.asarray(res.u, dtype=space.dtype)
            self._record = {
                "correction": float(res.correction),
                "violation": float(np.max(A @ u - b)) if len(b) else 0.0,
                "feasible": bool(res.feasible),
                "proposed_action": u_hat,
            }
            return u
        a = int(action)
        if not 0 <= a < space.n:
            raise ValueError(f"action must be an int in [0, {space.n}), got {action!r}")
        v = np.asarray(self._violation(x), dtype=np.float64)
        if v.shape != (space.n,):
            raise ValueError(f"violation must give one value per action, shape ({space.n},), got {v.shape}")
        feasible = bool(np.any(v <= 0))
        chosen = a if v[a] <= 0 else int(np.argmin(v))  # widest margin, or least unsafe
        self._record = {
            "correction": float(chosen != a),
            "violation": float(v[chosen]),
            "feasible": feasible,
            "proposed_action": a,
        }
        return chosen

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self._obs = obs
        info = {**info, **self._record, "cost": float(info.get("cost", 0.0))}
        return obs, reward, terminated, truncated, info
