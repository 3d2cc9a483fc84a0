"""A CBF safety filter for any agent: a Gymnasium wrapper that projects each action onto the safe set.

    env = SafetyFilter(ControlEnv("CartPole-v1", continuous=True))   # the env provides its spec
    env = SafetyFilter(env, rows=my_rows, state=my_state)            # or bring your own

The agent keeps its own loop; the base env only ever receives the filtered action, and ``info``
says what the filter did, so Stable-Baselines3, CleanRL or a hand-written loop need no change.
Environments with Safety-Gymnasium's step, ``(obs, reward, cost, terminated, truncated, info)``,
are filtered the same way and keep that step.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from cbfrl.host_projection import filter_one
from cbfrl.projection import project

RowsFn = Callable[[Any, np.ndarray], tuple[np.ndarray, np.ndarray]]
ViolationFn = Callable[[Any], np.ndarray]
StateFn = Callable[[gym.Env], Any]


class SafetyFilter(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Replace the agent's action by the nearest safe one before the base env sees it.

    * ``Box`` actions: ``u = argmin ‖u − û‖² s.t. A u ≤ b, low ≤ u ≤ high`` (eq 6, 43) by
      :func:`cbfrl.project`, with the rows ``rows(x, û)`` of the CBF condition linearised at the
      proposed action û (clipped to the box); an empty set gives the least-violation point in the
      box (``feasible=False``). Then, up to ``refine`` times, the rows are linearised again at the
      filtered action and û projected anew, so that a condition that is not affine in u holds
      where the action lands, not only where it was proposed; rows that come back unchanged end
      the refinement (an affine condition costs one extra ``rows`` call; ``refine=0`` saves it).
      ``margin`` tightens every row, ``A u ≤ b − margin`` (in units of the condition, as training's
      ``shield_margin``), for what the model leaves out.
    * ``Discrete`` actions: ``violation(x)`` per action (≤ 0 is safe, e.g. the one-step CBF
      condition); a safe action passes unchanged, an unsafe one is replaced by the safe action with
      the widest margin, and with no safe action by the least unsafe one (``feasible=False``).

    Args:
      env: the environment to filter.
      rows: ``(state, u_hat (d,)) → (A (k, d), b (k,))`` for Box actions.
      violation: ``state → (n,)`` for Discrete actions.
      state: ``env → state`` that ``rows`` / ``violation`` take.
      refine: at most this many re-linearisations at the filtered action (Box actions).
      margin: the rows' tightening ≥ 0 (Box actions).

    Any of the three functions left out is taken from ``env.unwrapped`` when it provides
    ``safety_rows``, ``action_violation`` or ``safety_state`` (as
    :class:`cbfrl.envs.control.ControlEnv` does); without ``safety_state``, the state is the
    latest observation.

    ``info`` gains ``correction`` (the filter's change of the action: ‖u − clip(û)‖, or 1.0 when a
    discrete action was replaced), ``clipped`` (‖clip(û) − û‖, what the box alone changed),
    ``violation`` (the model's largest row violation of the executed action, ≤ 0 when safe, with
    the rows linearised at the executed action itself wherever refinement is on, so that a
    condition nonlinear in u is reported where the action landed; the margin not counted),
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
        margin: float = 0.0,
    ):
        # (the arguments recorded, so that Gymnasium can rebuild the wrapped env: its spec, check_env)
        gym.utils.RecordConstructorArgs.__init__(
            self, rows=rows, violation=violation, state=state, refine=refine, margin=margin
        )
        gym.ActionWrapper.__init__(self, env)
        space = env.action_space
        base = env.unwrapped
        if not (isinstance(refine, int) and refine >= 0):
            raise ValueError(f"refine must be an int ≥ 0, got {refine!r}")
        if not (isinstance(margin, int | float) and math.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be a finite number ≥ 0, got {margin!r}")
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
            state = lambda e: e.unwrapped.safety_state()  # type: ignore[attr-defined]  # noqa: E731
        self._rows, self._violation, self._state_fn, self._refine = rows, violation, state, refine
        self._tighten = float(margin)
        self._space, self._box = space, isinstance(space, gym.spaces.Box)
        if isinstance(space, gym.spaces.Box):
            self._shape, self._dtype = space.shape, space.dtype
            self._lo, self._hi = space.low.astype(np.float64), space.high.astype(np.float64)
            # the rows' tightening per unit of ‖a‖₁ for the rounding of u to the space's dtype
            scale = max(1.0, float(np.abs(space.low).max()), float(np.abs(space.high).max()))
            self._margin = float(np.finfo(space.dtype).eps) * scale if space.dtype != np.float64 else 0.0
            # the kernel's record rounds the executed action to float32 or keeps float64
            self._f32 = space.dtype == np.float32
            self._kernel_record = space.dtype in (np.float32, np.float64)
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
        if self._rows is None:  # (the constructor refuses a Box without rows)
            raise RuntimeError("no rows function")
        A, b = self._rows(x, u)
        A, b = np.asarray(A, dtype=np.float64), np.asarray(b, dtype=np.float64)
        if A.ndim != 2 or A.shape[1] != u.shape[0] or b.shape != (A.shape[0],):
            raise ValueError(f"rows must give A (k, {u.shape[0]}) and b (k,), got {A.shape} and {b.shape}")
        return A, b

    def _project(self, x: Any, u_hat: np.ndarray, A: np.ndarray, b: np.ndarray):
        """``(u, feasible, record)``: the projection of û onto the rows tightened by what rounding
        u to the space's dtype can cost, ``b − ε·scale·‖a‖₁`` (so a policy riding the boundary,
        h = 0, is not pushed past it), and the record of the executed action (see
        ``cbfrl.host_projection.filter_one``). On the host in one call where it can be; else by
        :func:`cbfrl.project` (an empty set's least-violation point, or an error that names the
        input), with the record None."""
        b = b - self._tighten if self._tighten else b
        out = filter_one(u_hat, A, b, self._lo, self._hi, self._margin, self._f32)
        if out is not None:
            record = out[1] if self._kernel_record else None
            if record is not None and self._tighten:
                record[0] -= self._tighten  # (the violation of the untightened rows)
            return out[0], True, record
        try:
            res = project(u_hat, A, b - np.abs(A).sum(axis=1) * self._margin, self._lo, self._hi)
        except ValueError:  # a NaN or inf from the user's rows, named as theirs
            if np.isnan(A).any() or np.isnan(b).any():
                what = "NaN"
            elif not np.isfinite(A).all() or np.isneginf(b).any():
                what = "inf" if np.isfinite(b).all() else "-inf in b"
            else:
                raise
            where = f"state {x!r} and proposal {u_hat.tolist()}"
            raise ValueError(f"the rows function returned {what} at {where}: A {A.tolist()}, b {b.tolist()}") from None
        return np.asarray(res.u, np.float64), bool(res.feasible), None

    def action(self, action):
        x = self._state()
        space = self._space  # (read once: a wrapper's action_space is a chain of properties)
        if self._box:
            u_hat = np.asarray(action, dtype=np.float64)
            if u_hat.shape != self._shape:
                raise ValueError(f"action must have shape {space.shape}, got {u_hat.shape}")
            # (a finite sum proves every entry finite; an overflowing one is looked at entry-wise)
            if not (math.isfinite(sum(u_hat.tolist())) or np.isfinite(u_hat).all()):
                raise ValueError(f"action must be finite, got {action!r}")
            clipped = np.minimum(np.maximum(u_hat, self._lo), self._hi)
            A, b = self._rows_at(x, clipped)
            u, feasible, record = self._project(x, u_hat, A, b)
            for k in range(self._refine):
                A_k, b_k = self._rows_at(x, u)
                if (A_k is A or np.array_equal(A_k, A)) and (b_k is b or np.array_equal(b_k, b)):
                    break  # the rows do not depend on where they are linearised
                A, b = A_k, b_k
                u, feasible, record = self._project(x, u_hat, A, b)
                if k + 1 == self._refine:  # the last: report the condition where the action lands
                    A, b = self._rows_at(x, u.astype(self._dtype).astype(np.float64))
                    record = None
            u = u.astype(self._dtype)
            if record is None:
                executed, c = u.astype(np.float64), clipped.tolist()
                violation = float((A @ executed - b).max()) if len(b) else 0.0
                record = [violation, math.dist(executed.tolist(), c), math.dist(c, u_hat.tolist())]
            self._record = {
                "correction": record[1],
                "clipped": record[2],
                "violation": record[0],
                "feasible": feasible,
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
