"""The environments, and the task lists the algorithms register with (one place for every env id).

Each list maps an environment id to a function that builds the task an algorithm trains on: a
:class:`~cbfrl.envs.base.SafeTask` (JAX-native), a :class:`~cbfrl.envs.base.HostTask` (MuJoCo,
stepped on the host) or, for tabular Q-learning, the finite MDP's tables."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

from cbfrl.envs import control, intersection, locomotion, toy
from cbfrl.envs.base import Box, Discrete, HostEnvs, HostTask, SafeTask, Step

__all__ = ["CONTINUOUS", "CONTROL", "LOCOMOTION", "TOY", "Box", "Discrete", "HostEnvs", "HostTask", "SafeTask", "Step"]


def _compose(outer: Callable, inner: Callable) -> Callable:
    return lambda: outer(inner())


CONTROL: dict[str, Callable[[], SafeTask]] = {
    "MountainCar-v0": _compose(control.discrete, control.mountain_car),
    "CartPole-v1": _compose(control.discrete, control.cart_pole),
    "Acrobot-v1": _compose(control.discrete, control.acrobot),
}
"""Classic control with its barriers, discrete actions."""

CONTINUOUS: dict[str, Callable[[], SafeTask]] = {
    **{name: _compose(control.continuous, make) for name, make in control.TASKS.items()},
    "Intersection": intersection.task,
}
"""The JAX-native tasks with a continuous input: classic control's (push, force, torque) and the
intersection."""

LOCOMOTION: dict[str, Callable[[], HostTask]] = {
    name: partial(lambda spec: spec, spec) for name, spec in locomotion.SPECS.items()
}
"""Gymnasium's MuJoCo tasks with Safety-Gymnasium's velocity limits (host-side environments)."""

TOY: dict[str, Callable[[], toy.ToyMDP]] = {f"MDP-{i}": partial(toy.paper_mdp, i) for i in (1, 2, 3)}
"""The toy MDPs of Table 1 as tables (:func:`cbfrl.envs.toy.task` makes each a SafeTask)."""
