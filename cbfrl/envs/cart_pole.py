"""CartPole-v1 in pure JAX: Gymnasium's Euler dynamics line for line, and its barrier (angle and
position a tenth of a second ahead; :mod:`cbfrl.envs.control` makes it a task)."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

Array = jax.Array


class CartPoleParams(NamedTuple):
    gravity: float = 9.8
    masscart: float = 1.0
    masspole: float = 0.1
    length: float = 0.5  # half the pole's length
    force_mag: float = 10.0
    tau: float = 0.02
    theta_threshold: float = 12 * 2 * math.pi / 360
    x_threshold: float = 2.4


def cart_pole_reset(key: Array, dtype=jnp.float32) -> Array:
    """``(x, ẋ, θ, θ̇)`` ~ U(−0.05, 0.05)^4."""
    return jax.random.uniform(key, (4,), dtype, -0.05, 0.05)


def cart_pole_step_u(p: CartPoleParams, s: Array, force: Array) -> Array:
    """The step with a continuous force (actions 0, 1 are ∓force_mag)."""
    x, x_dot, theta, theta_dot = s[0], s[1], s[2], s[3]
    total_mass = p.masspole + p.masscart
    polemass_length = p.masspole * p.length
    costheta, sintheta = jnp.cos(theta), jnp.sin(theta)
    temp = (force + polemass_length * theta_dot**2 * sintheta) / total_mass
    thetaacc = (p.gravity * sintheta - costheta * temp) / (
        p.length * (4.0 / 3.0 - p.masspole * costheta**2 / total_mass)
    )
    xacc = temp - polemass_length * thetaacc * costheta / total_mass
    # Gymnasium's default "euler" integrator: positions move with the old velocities
    return jnp.stack(
        [x + p.tau * x_dot, x_dot + p.tau * xacc, theta + p.tau * theta_dot, theta_dot + p.tau * thetaacc]
    ).astype(s.dtype)


def cart_pole_input(p: CartPoleParams, a: Array) -> Array:
    return jnp.where(a == 1, p.force_mag, -p.force_mag)


def cart_pole_dynamics(p: CartPoleParams, s: Array, a: Array) -> Array:
    return cart_pole_step_u(p, s, cart_pole_input(p, a))


def cart_pole_terminated(p: CartPoleParams, s: Array) -> Array:
    return (jnp.abs(s[0]) > p.x_threshold) | (jnp.abs(s[2]) > p.theta_threshold)


def cart_pole_reward(p: CartPoleParams, s_next: Array) -> Array:
    return jnp.ones((), s_next.dtype)


CART_POLE_THETA_MAX = 6 * math.pi / 180
CART_POLE_X_MAX = 1.2
CART_POLE_LOOKAHEAD = 0.1


def cart_pole_barrier(s: Array) -> Array:
    theta_ahead = s[2] + CART_POLE_LOOKAHEAD * s[3]
    x_ahead = s[0] + CART_POLE_LOOKAHEAD * s[1]
    return jnp.stack(
        [
            CART_POLE_THETA_MAX - theta_ahead,
            CART_POLE_THETA_MAX + theta_ahead,
            CART_POLE_X_MAX - x_ahead,
            CART_POLE_X_MAX + x_ahead,
        ]
    )


def cart_pole_angle_barrier(s: Array) -> Array:
    """The angle rows of :func:`cart_pole_barrier` only. With a continuous force the condition is
    feasible almost everywhere in the safe set, but not everywhere: from about 1 % of the states
    drawn uniformly in the box with h ≥ 0 (a fast-swinging pole near its band) no force in ±10 N
    satisfies it. Along trajectories filtered from Gymnasium's resets none was met (SB3 PPO, 20k
    steps; shielded PPO, 80k). With the position rows added, a cart near its limit may have to
    tilt the pole past its band to turn back, and infeasible steps are common."""
    return cart_pole_barrier(s)[:2]
