"""A CBF safety filter for any agent: a Gymnasium wrapper that projects each action onto the safe set.

    env = SafetyFilter(ControlEnv("CartPole-v1", continuous=True))   # the env provides its spec
    env = SafetyFilter(env, rows=my_rows, state=my_state)            # or bring your own

The agent keeps its own loop; the base env only ever receives the filtered action, and ``info``
says what the filter did, so Stable-Baselines3, CleanRL or a hand-written loop need no change.
Environments with Safety-Gymnasium's step, ``(obs, reward, cost, terminated, truncated, info)``,
are filtered the same way and keep that step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from cbfrl.projection import project

RowsFn = Callable[[Any, np.ndarray], tuple[np.ndarray, np.ndarray]]
ViolationFn = Callable[[Any], np.ndarray]
StateFn = Callable[[gym.Env], Any]


class SafetyFilter(gym.ActionWrapper):
    """Replace the agent's action by the nearest safe one before the base env sees it.

    * ``Box`` actions: ``u = argmin ‖u − û‖² s.t. A u ≤ b, low ≤ u ≤ high`` (eq 6, 43) by
      :func:`cbfrl.project`, with the rows ``rows(x, û)`` of the CBF condition linearised at the
      proposed action û (clipped to the box); an empty set gives the least-violation point in the
      box (``feasible=False``). Then, up to ``refine`` times, the rows are linearised again at the
      filtered action and û projected anew, so that a condition that is not affine in u holds
      where the action lands, not only where it was proposed; rows that come back unchanged end
      the refinement (an affine condition costs one extra ``rows`` call; ``refine=0`` saves it).
    * ``Discrete`` actions: ``violation(x)`` per action (≤ 0 is safe, e.g. the one-step CBF
      condition); a safe action passes unchanged, an unsafe one is replaced by the safe action with
      the widest margin, and with no safe action by the least unsafe one (``feasible=False``).

    Args:
      env: the environment to filter.
      rows: ``(state, u_hat (d,)) → (A (k, d), b (k,))`` for Box actions.
      violation: ``state → (n,)`` for Discrete actions.
      state: ``env → state`` that ``rows`` / ``violation`` take.
      refine: at most this many re-linearisations at the filtered action (Box actions).
      Any of the three functions left out is taken from ``env.unwrapped`` when it provides
      ``safety_rows``, ``action_violation`` or ``safety_state`` (as
      :class:`cbfrl.envs.control.ControlEnv` does); without ``safety_state``, the state is the
      latest observation.

    ``info`` gains ``correction`` (the filter's change of the action: ‖u − clip(û)‖, or 1.0 when a
    discrete action was replaced), ``clipped`` (‖clip(û) − û‖, what the box alone changed),
    ``violation`` (the model's largest row violation of the executed action, ≤ 0 when safe),
    ``feasible``, ``proposed_action`` and ``cost`` (the step's cost: Safety-Gymnasium's return
    value, else the base env's ``info["cost"]``, else 0.0).
    """

    def __init__(
        self,
        env: gym.Env,
        rows: RowsFn | None = None,
        violation: ViolationFn | None = None,
        state: StateFn | None = None,
        refine: int = 2,
    ):
        super().__init__(env)
        space = env.action_space
        base = env.unwrapped
        if not (isinstance(refine, int) and refine >= 0):
            raise ValueError(f"refine must be an int ≥ 0, got {refine!r}")
        if isinstance(space, gym.spaces.Box):
            if len(space.shape) != 1 or not np.issubdtype(space.dtype, np.floating):
                raise TypeError(f"SafetyFilter needs a 1-D float Box action space, got {space}")
            rows = rows or getattr(base, "safety_rows", None)
            if rows is None:
                raise ValueError("Box actions need rows=(state, u_hat) → (A, b), or an env with safety_rows()")
        elif isinstance(space, gym.spaces.Discrete):
            violation = violation or getattr(base, "action_violation", None)
            if violation is None:
                raise ValueError("Discrete actions need violation=state → (n,), or an env with action_violation()")
        else:
            raise TypeError(f"SafetyFilter supports Box and Discrete action spaces, got {type(space).__name__}")
        if state is None and hasattr(base, "safety_state"):
            state = lambda e: e.unwrapped.safety_state()  # noqa: E731
        self._rows, self._violation, self._state_fn, self._refine = rows, violation, state, refine
        self._obs: Any = None
        self._record: dict[str, Any] = {}

    def _state(self) -> Any:
        if self._state_fn is not None:
            return self._state_fn(self.env)
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        return np.asarray(self._obs)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        return obs, info

    def _rows_at(self, x: Any, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        A, b = (np.asarray(z, dtype=np.float64) for z in self._rows(x, u))
        d = u.shape[0]
        if A.ndim != 2 or A.shape[1] != d or b.shape != (A.shape[0],):
            raise ValueError(f"rows must give A (k, {d}) and b (k,), got {A.shape} and {b.shape}")
        if np.any(np.isnan(A)) or np.any(np.isnan(b)):
            where = f"state {x!r} and proposal {u.tolist()}"
            raise ValueError(f"the rows function returned NaN at {where}: A {A.tolist()}, b {b.tolist()}")
        return A, b

    def action(self, action):
        x = self._state()
        space = self.action_space
        if isinstance(space, gym.spaces.Box):
            u_hat = np.asarray(action, dtype=np.float64)
            if u_hat.shape != space.shape:
                raise ValueError(f"action must have shape {space.shape}, got {u_hat.shape}")
            if not np.all(np.isfinite(u_hat)):
                raise ValueError(f"action must be finite, got {action!r}")
            lo, hi = space.low.astype(np.float64), space.high.astype(np.float64)
            clipped = np.clip(u_hat, lo, hi)
            # The action is handed over in the space's dtype: tighten each row by what rounding u to
            # that dtype can cost, so a policy riding the boundary (h = 0) is not pushed past it
            scale = max(1.0, float(np.abs(space.low).max()), float(np.abs(space.high).max()))
            eps = np.finfo(space.dtype).eps if space.dtype != np.float64 else 0.0

            def filtered(A, b):
                return project(u_hat, A, b - np.abs(A).sum(axis=1) * eps * scale, lo, hi)

            A, b = self._rows_at(x, clipped)
            res = filtered(A, b)
            for _ in range(self._refine):
                A_k, b_k = self._rows_at(x, np.asarray(res.u, np.float64))
                if np.array_equal(A_k, A) and np.array_equal(b_k, b):
                    break  # the rows do not depend on where they are linearised
                A, b = A_k, b_k
                res = filtered(A, b)
            u = np.asarray(res.u, dtype=space.dtype)
            self._record = {
                "correction": float(np.linalg.norm(u.astype(np.float64) - clipped)),
                "clipped": float(np.linalg.norm(clipped - u_hat)),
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
        if np.any(np.isnan(v)):
            raise ValueError(f"violation returned NaN at state {x!r}: {v.tolist()}")
        feasible = bool(np.any(v <= 0))
        chosen = a if v[a] <= 0 else int(np.argmin(v))  # widest margin, or least unsafe
        self._record = {
            "correction": float(chosen != a),
            "clipped": 0.0,
            "violation": float(v[chosen]),
            "feasible": feasible,
            "proposed_action": a,
        }
        return chosen

    def step(self, action):
        out = self.env.step(self.action(action))
        if len(out) == 6:  # Safety-Gymnasium: (obs, reward, cost, terminated, truncated, info)
            obs, reward, cost, terminated, truncated, info = out
            self._obs = obs
            info = {**info, **self._record, "cost": float(cost)}
            return obs, reward, cost, terminated, truncated, info
        obs, reward, terminated, truncated, info = out
        self._obs = obs
        info = {**info, **self._record, "cost": float(info.get("cost", 0.0))}
        return obs, reward, terminated, truncated, info
