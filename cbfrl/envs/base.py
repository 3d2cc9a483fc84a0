"""The one shape of a task every algorithm trains on.

A :class:`SafeTask` is a system as pure JAX functions of an explicit state, gymnax-style: the
system's constants live in its own params record (``control.CartPoleParams``,
``intersection.Scenario``, …) closed over by the functions, and the state is whatever pytree the
system needs (an array, ``intersection.Traffic``), of plain arrays so that a checkpoint can save
it. Randomness that a step needs (the intersection's noise, a toy MDP's transition draw) is
carried in the state (a key as its ``jax.random.key_data``), so ``step`` is a function of its
arguments alone. The safety specification is one of

* ``rows(state, u_hat) → (A (m, d), b (m,))``: the CBF condition as half-spaces ``A u ≤ b`` of a
  continuous input (a :class:`Box`), from the nominal model linearised at ``u_hat``, the input the
  agent proposes (a barrier that is not affine in u is linearised where the agent is going);
* ``violation(state) → (n,)``: per discrete action (a :class:`Discrete`), how much it breaks the
  one-step CBF condition; the safe set is where it is ``≤ 0`` (the least-unsafe action is the
  smallest when none is).

The MuJoCo tasks are not JAX functions: their engine steps on the host. :class:`HostEnvs` is what
a host-side driver needs from such a vector of environments (``locomotion.VelocityEnvs``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

import jax
import numpy as np

Array = jax.Array
State = Any
"""A task's state: an array or any pytree of arrays."""


class Step(NamedTuple):
    """One transition of a task."""

    state: State
    reward: Array
    terminated: Array
    """The task's own end (goal reached, pole fallen): no bootstrap from the next state."""
    violated: Array
    """The step left the safe set (``h(x') < 0``, a collision)."""
    cost: Array
    """The step's safety cost (1.0 on a violation in the JAX-native tasks)."""


@dataclass(frozen=True)
class Discrete:
    """Actions ``0, …, n − 1``."""

    n: int

    def __post_init__(self):
        if not (isinstance(self.n, int) and self.n >= 1):
            raise ValueError(f"a Discrete action set needs n ≥ 1 actions, got {self.n!r}")


@dataclass(frozen=True)
class Box:
    """Continuous inputs ``lo ≤ u ≤ hi`` (per component)."""

    lo: tuple[float, ...]
    hi: tuple[float, ...]

    def __post_init__(self):
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        if lo.ndim != 1 or lo.shape != hi.shape or lo.size == 0:
            raise ValueError(f"a Box needs lo and hi of one length ≥ 1, got {self.lo} and {self.hi}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise ValueError(f"a Box needs finite lo < hi in every component, got {self.lo} and {self.hi}")

    @property
    def dim(self) -> int:
        return len(self.lo)


@dataclass(frozen=True)
class SafeTask:
    """A task as the JAX-native algorithms see it (see the module docstring). Hashable by
    identity, so a jitted program closes over it."""

    name: str
    obs_dim: int
    horizon: int
    """Steps per episode (the time limit)."""
    actions: Discrete | Box
    r_low: float
    r_high: float
    """NER's 0 and 1 (:func:`cbfrl.metrics.ner_affine`)."""
    reset: Callable[[Array], State]
    """``key → state``."""
    observe: Callable[[State], Array]
    """``state → (obs_dim,)``."""
    step: Callable[[State, Array, Array], Step]
    """``(state, action, t) → Step`` of the true dynamics at episode step ``t`` (an int action of a
    :class:`Discrete`, a ``(d,)`` input of a :class:`Box`, applied as given: callers clip)."""
    rows: Callable[[State, Array], tuple[Array, Array]] | None = None
    """:class:`Box` tasks: ``(state, u_hat (d,)) → (A (m, d), b (m,))``, the CBF condition of the
    nominal model linearised at the proposed input ``u_hat``."""
    violation: Callable[[State], Array] | None = None
    """:class:`Discrete` tasks: ``state → (n,)``, each action's violation of the one-step CBF
    condition (safe where ≤ 0)."""
    render: Callable[[State], Any] | None = None
    """A host function ``state → (H, W, 3) uint8`` frame, for ``cbfrl eval --video`` (optional)."""

    __hash__ = object.__hash__
    __eq__ = object.__eq__

    def __post_init__(self):
        if not isinstance(self.actions, Discrete | Box):
            raise TypeError(f"a SafeTask's actions must be a Discrete or a Box, got {type(self.actions).__name__}")
        checks = {
            "obs_dim": isinstance(self.obs_dim, int) and self.obs_dim >= 1,
            "horizon": isinstance(self.horizon, int) and self.horizon >= 1,
            "r_high": float(self.r_high) > float(self.r_low),
            "reset": callable(self.reset),
            "observe": callable(self.observe),
            "step": callable(self.step),
            "rows": self.rows is None or (callable(self.rows) and isinstance(self.actions, Box)),
            "violation": self.violation is None or (callable(self.violation) and isinstance(self.actions, Discrete)),
            "render": self.render is None or callable(self.render),
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            hint = "rows go with a Box, violation with a Discrete"
            raise ValueError(f"invalid SafeTask field(s) {bad} of task {self.name!r} ({hint})")

    @property
    def n_actions(self) -> int:
        """The number of actions of a :class:`Discrete` task."""
        if not isinstance(self.actions, Discrete):
            raise TypeError(f"task {self.name!r} has continuous inputs, not discrete actions")
        return self.actions.n

    @property
    def act_dim(self) -> int:
        """The input dimension of a :class:`Box` task."""
        return self._box().dim

    @property
    def lo(self) -> tuple[float, ...]:
        return self._box().lo

    @property
    def hi(self) -> tuple[float, ...]:
        return self._box().hi

    def _box(self) -> Box:
        if not isinstance(self.actions, Box):
            raise TypeError(f"task {self.name!r} has discrete actions, not a continuous input")
        return self.actions


def require(task: Any, actions: type, safety: str | None, algorithm: str) -> SafeTask:
    """``task`` if it is a :class:`SafeTask` with that kind of actions and (unless None) that
    safety function; a clear error otherwise."""
    if not isinstance(task, SafeTask):
        raise TypeError(f"{algorithm} trains on a cbfrl.envs.base.SafeTask, got {type(task).__name__}")
    if not isinstance(task.actions, actions):
        kind = "discrete actions" if actions is Discrete else "a continuous input (a Box)"
        raise ValueError(f"{algorithm} needs a task with {kind}; {task.name!r} has {task.actions}")
    if safety is not None and getattr(task, safety) is None:
        raise ValueError(f"{algorithm} needs the task's `{safety}`; {task.name!r} has none")
    return task


@runtime_checkable
class HostEnvs(Protocol):
    """``len(envs)`` copies of a task whose engine steps on the host (the MuJoCo tasks): what a
    host-side driver (:mod:`cbfrl.algos.po.host_driver`) calls. Their state lives in the engine, not in
    JAX; a snapshot of plain arrays restores it (checkpoints)."""

    obs_dim: int
    act_dim: int
    lo: np.ndarray
    hi: np.ndarray
    """The input box."""

    def __len__(self) -> int: ...

    def reset(self, i: int, seed: int) -> np.ndarray:
        """Reset copy ``i`` from ``seed``: its observation."""
        ...

    def rows(self, i: int, u_hat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The CBF rows ``(A (m, d), b (m,))`` of copy ``i``, linearised at the proposed input."""
        ...

    def step(self, i: int, u: np.ndarray) -> tuple[np.ndarray, float, bool, float]:
        """Step copy ``i`` with input u: ``(observation, reward, terminated, cost)``."""
        ...

    def step_all(
        self,
        u_hat: np.ndarray,
        choose: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        rows: bool = True,
    ) -> tuple[np.ndarray, list[tuple[np.ndarray, float, bool, float]], np.ndarray, np.ndarray]:
        """Step every copy at its proposal ``u_hat: (n, d)`` with its rows there, or at
        ``choose(A, b)`` where that differs: ``(u, [(obs, reward, terminated, cost)], A, b)``;
        ``rows=False``: every copy at its clipped proposal, without rows (``A: (n, 0, d)``)."""
        ...

    def snapshot(self, i: int) -> dict[str, np.ndarray]: ...

    def restore(self, i: int, snap: dict[str, np.ndarray]) -> np.ndarray | None:
        """Put copy ``i`` back into ``snap``'s state: None; or, for envs whose state is not arrays
        (a Gymnasium env), reset it instead and return its first observation."""
        ...


@runtime_checkable
class HostTask(Protocol):
    """A host-side task: its constants, and a way to build its :class:`HostEnvs`
    (``locomotion.Spec``)."""

    env_id: str
    horizon: int
    r_low: float
    r_high: float
    rows: int
    """The number m of CBF rows per state."""

    def make(self, n: int) -> HostEnvs:
        """``n`` fresh copies."""
        ...
