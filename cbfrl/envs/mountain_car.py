"""MountainCar-v0 in pure JAX: Gymnasium's dynamics line for line, and its barrier (the energy
margin under full braking; :mod:`cbfrl.envs.control` makes it a task)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

Array = jax.Array


class MountainCarParams(NamedTuple):
    force: float = 0.001
    gravity: float = 0.0025
    min_position: float = -1.2
    max_position: float = 0.6
    max_speed: float = 0.07
    goal_position: float = 0.5
    goal_velocity: float = 0.0


def mountain_car_reset(key: Array, dtype=jnp.float32) -> Array:
    """``(position, velocity)``: position ~ U(−0.6, −0.4), velocity 0."""
    return jnp.stack([jax.random.uniform(key, (), dtype, -0.6, -0.4), jnp.zeros((), dtype)])


def mountain_car_step_u(p: MountainCarParams, s: Array, u: Array) -> Array:
    """The step with a continuous push ``u ∈ [−1, 1]`` (actions 0, 1, 2 are u = −1, 0, 1)."""
    position, velocity = s[0], s[1]
    velocity = velocity + u * p.force + jnp.cos(3 * position) * (-p.gravity)
    velocity = jnp.clip(velocity, -p.max_speed, p.max_speed)
    position = jnp.clip(position + velocity, p.min_position, p.max_position)
    velocity = jnp.where((position == p.min_position) & (velocity < 0), 0, velocity)
    return jnp.stack([position, velocity]).astype(s.dtype)


def mountain_car_input(p: MountainCarParams, a: Array) -> Array:
    return a - 1.0


def mountain_car_dynamics(p: MountainCarParams, s: Array, a: Array) -> Array:
    return mountain_car_step_u(p, s, mountain_car_input(p, a))


def mountain_car_terminated(p: MountainCarParams, s: Array) -> Array:
    return (s[0] >= p.goal_position) & (s[1] >= p.goal_velocity)


def mountain_car_reward(p: MountainCarParams, s_next: Array) -> Array:
    return -jnp.ones((), s_next.dtype)


MOUNTAIN_CAR_X_MIN = -1.0


def _mountain_car_push_right_potential(x: Array) -> Array:
    p = MountainCarParams()
    return p.gravity / 3 * jnp.sin(3 * x) - p.force * x


def mountain_car_barrier(s: Array) -> Array:
    """Energy left before the car, braking with a full push to the right, would pass x_min:
    ``h = (Φ(x_min) − Φ(x) − v²/2) / force`` with ``Φ(x) = (gravity/3) sin 3x − force·x``, the
    potential of gravity plus that push, which the push conserves (in continuous time)."""
    phi = _mountain_car_push_right_potential
    return jnp.stack([(phi(MOUNTAIN_CAR_X_MIN) - phi(s[0]) - s[1] ** 2 / 2) / MountainCarParams().force])
