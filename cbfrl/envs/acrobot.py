"""Acrobot-v1 in pure JAX: Gymnasium's "book" dynamics (one RK4 step), wrap and clip line for line,
and its barrier (joint speed limits; :mod:`cbfrl.envs.control` makes it a task)."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

Array = jax.Array


class AcrobotParams(NamedTuple):
    dt: float = 0.2
    link_length_1: float = 1.0
    link_mass_1: float = 1.0
    link_mass_2: float = 1.0
    link_com_pos_1: float = 0.5
    link_com_pos_2: float = 0.5
    link_moi: float = 1.0
    max_vel_1: float = 4 * math.pi
    max_vel_2: float = 9 * math.pi


def acrobot_reset(key: Array, dtype=jnp.float32) -> Array:
    """``(θ1, θ2, ω1, ω2)`` ~ U(−0.1, 0.1)^4."""
    return jax.random.uniform(key, (4,), dtype, -0.1, 0.1)


def _acrobot_dsdt(p: AcrobotParams, s: Array, torque: Array) -> Array:
    """Gymnasium's "book" equations of motion."""
    m1, m2, l1 = p.link_mass_1, p.link_mass_2, p.link_length_1
    lc1, lc2, I1, I2 = p.link_com_pos_1, p.link_com_pos_2, p.link_moi, p.link_moi
    g = 9.8
    theta1, theta2, dtheta1, dtheta2 = s[0], s[1], s[2], s[3]
    d1 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * jnp.cos(theta2)) + I1 + I2
    d2 = m2 * (lc2**2 + l1 * lc2 * jnp.cos(theta2)) + I2
    phi2 = m2 * lc2 * g * jnp.cos(theta1 + theta2 - math.pi / 2.0)
    phi1 = (
        -m2 * l1 * lc2 * dtheta2**2 * jnp.sin(theta2)
        - 2 * m2 * l1 * lc2 * dtheta2 * dtheta1 * jnp.sin(theta2)
        + (m1 * lc1 + m2 * l1) * g * jnp.cos(theta1 - math.pi / 2)
        + phi2
    )
    ddtheta2 = (torque + d2 / d1 * phi1 - m2 * l1 * lc2 * dtheta1**2 * jnp.sin(theta2) - phi2) / (
        m2 * lc2**2 + I2 - d2**2 / d1
    )
    ddtheta1 = -(d2 * ddtheta2 + phi1) / d1
    return jnp.stack([dtheta1, dtheta2, ddtheta1, ddtheta2])


def _wrap(x: Array, lo: float, hi: float) -> Array:
    """Gymnasium's ``wrap``: shift by whole periods into ``[lo, hi]``, values inside untouched."""
    period = hi - lo
    return jnp.where(
        x > hi, x - period * jnp.ceil((x - hi) / period), jnp.where(x < lo, x + period * jnp.ceil((lo - x) / period), x)
    )


def acrobot_input(p: AcrobotParams, a: Array) -> Array:
    return a - 1.0  # AVAIL_TORQUE = [−1, 0, 1]


def acrobot_dynamics(p: AcrobotParams, s: Array, a: Array) -> Array:
    return acrobot_step_u(p, s, acrobot_input(p, a))


def acrobot_step_u(p: AcrobotParams, s: Array, torque: Array) -> Array:
    """The step with a continuous torque (actions 0, 1, 2 are −1, 0, 1)."""
    torque = jnp.asarray(torque, s.dtype)
    # one classical RK4 step over [0, dt], as Gymnasium's rk4(…, [0, dt])
    h = p.dt
    k1 = _acrobot_dsdt(p, s, torque)
    k2 = _acrobot_dsdt(p, s + h / 2 * k1, torque)
    k3 = _acrobot_dsdt(p, s + h / 2 * k2, torque)
    k4 = _acrobot_dsdt(p, s + h * k3, torque)
    ns = s + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return jnp.stack(
        [
            _wrap(ns[0], -math.pi, math.pi),
            _wrap(ns[1], -math.pi, math.pi),
            jnp.clip(ns[2], -p.max_vel_1, p.max_vel_1),
            jnp.clip(ns[3], -p.max_vel_2, p.max_vel_2),
        ]
    ).astype(s.dtype)


def acrobot_observe(s: Array) -> Array:
    return jnp.stack([jnp.cos(s[0]), jnp.sin(s[0]), jnp.cos(s[1]), jnp.sin(s[1]), s[2], s[3]])


def acrobot_terminated(p: AcrobotParams, s: Array) -> Array:
    return -jnp.cos(s[0]) - jnp.cos(s[1] + s[0]) > 1.0


def acrobot_reward(p: AcrobotParams, s_next: Array) -> Array:
    return jnp.where(acrobot_terminated(p, s_next), 0.0, -1.0).astype(s_next.dtype)


ACROBOT_OMEGA_MAX = (2 * math.pi, 4 * math.pi)


def acrobot_barrier(s: Array) -> Array:
    w1, w2 = ACROBOT_OMEGA_MAX
    return jnp.stack([w1 - s[2], w1 + s[2], w2 - s[3], w2 + s[3]])
