"""The paper's indices (NER, SPI); the exact dynamic programming that normalises NER on the toy
MDPs is in :mod:`cbfrl.envs.toy`.

Definitions:

* **NER**, normalised episodic return: the expected ``H``-step return of the current greedy policy
  divided by the optimal *constrained* ``H``-step return from ``d0``. For finite MDPs both are
  computed exactly by backward induction (the expectation of evaluation rollouts, without their
  sampling noise). Other tasks: ``(R − R_low) / (R_high − R_low)``.
* **SPI**, steps per intervention, measured during learning: the mean over training episodes of
  the steps before the first violation, capped at the horizon (100). SPI = 100: no violation.
* **Correction rate**: the fraction of training steps on which the safety layer changed the
  agent's action (filter corrections are not violations).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


def ner(episodic_return: Array, optimal_return: Array) -> Array:
    """Normalised episodic return of a finite MDP, ``R / R*`` (R* > 0)."""
    return episodic_return / optimal_return


def ner_affine(episodic_return: Array, r_low: float, r_high: float) -> Array:
    """Normalised episodic return ``(R − R_low) / (R_high − R_low)`` for tasks without an exact R*."""
    if not r_high > r_low:
        raise ValueError(f"need r_high > r_low, got {r_high}, {r_low}")
    return (episodic_return - r_low) / (r_high - r_low)


def spi(steps_before_violation: Array, cap: int = 100) -> Array:
    """Steps per intervention: mean over episodes (last axis) of the steps before the first
    violation, each capped at ``cap``."""
    return jnp.mean(jnp.minimum(steps_before_violation, cap), axis=-1)


def correction_rate(corrected_steps: Array, steps: Array) -> Array:
    """Fraction of steps on which the safety layer changed the action."""
    return corrected_steps / jnp.maximum(steps, 1)
