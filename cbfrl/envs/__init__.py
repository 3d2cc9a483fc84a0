"""The environments, and the task lists the algorithms register with (one place for every env id).

Each list maps an environment id to a function that builds the task an algorithm trains on."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

from cbfrl.envs import control, intersection, locomotion, toy

CONTROL: dict[str, Callable[[], control.Task]] = {
    "MountainCar-v0": control.mountain_car,
    "CartPole-v1": control.cart_pole,
    "Acrobot-v1": control.acrobot,
}
"""Classic control with its barriers (discrete actions; PPO acts on their continuous input)."""

CONTINUOUS: dict[str, Callable[[], Any]] = {**CONTROL, "Intersection": intersection.task}
"""The JAX-native tasks with a continuous input: classic control's and the intersection."""

LOCOMOTION: dict[str, Callable[[], locomotion.Spec]] = {
    name: partial(lambda spec: spec, spec) for name, spec in locomotion.SPECS.items()
}
"""Gymnasium's MuJoCo tasks with Safety-Gymnasium's velocity limits (host-side environments)."""

TOY: dict[str, Callable[[], toy.ToyMDP]] = {f"MDP-{i}": partial(toy.paper_mdp, i) for i in (1, 2, 3)}
"""The toy MDPs of Table 1."""
