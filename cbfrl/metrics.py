"""The paper's indices (NER, SPI); the exact dynamic programming that normalises NER on the toy
MDPs is in :mod:`cbfrl.envs.toy`.

Definitions:

* **NER**, normalised episodic return: the expected ``H``-step return of the current greedy policy
  divided by the optimal *constrained* ``H``-step return from ``d0``. For finite MDPs both are
  computed exactly by backward induction (the expectation of evaluation rollouts, without their
  sampling noise). Other tasks: ``(R − R_low) / (R_high − R_low)``.
* **SPI**, steps per intervention, measured during learning: training is cut into windows of
  :data:`SPI_WINDOW` steps (a window also closes at an episode's end); each window scores the
  position of its first violation, or the window's length without one; SPI is the mean score
  (:func:`spi_window`, :func:`spi`). SPI = 100: no violation. Where a violation ends the episode
  and episodes are at most 100 steps (the toy MDPs), a window is an episode and its score the
  steps before the first violation.
* **Correction rate**: the fraction of training steps on which the safety layer changed the
  agent's action (filter corrections are not violations).

Every driver and table computes these here; ``xp`` is ``jax.numpy`` (the default, traced code) or
``numpy`` (host loops and run records).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

Array = jax.Array

SPI_WINDOW = 100
"""SPI's window: training episodes are cut into windows of this many steps."""


def ner(episodic_return: Array, optimal_return: Array) -> Array:
    """Normalised episodic return of a finite MDP, ``R / R*`` (R* > 0)."""
    return episodic_return / optimal_return


def ner_affine(episodic_return: Array, r_low: float, r_high: float) -> Array:
    """Normalised episodic return ``(R − R_low) / (R_high − R_low)`` for tasks without an exact R*."""
    if not r_high > r_low:
        raise ValueError(f"need r_high > r_low, got {r_high}, {r_low}")
    return (episodic_return - r_low) / (r_high - r_low)


def spi_window(violated, t1, done, first=0, xp: Any = jnp):
    """One step of SPI's windows, ending at episode time ``t1`` (1, 2, …): ``(closes, score, first)``.

    A window closes every :data:`SPI_WINDOW` steps and at the episode's end, and scores the
    position (1…``SPI_WINDOW``) of its first violation, or ``SPI_WINDOW`` without one. ``first``
    carries that position (0: none yet) between steps; where a violation ends the episode it is
    always 0 and may be left out. ``score`` is 0 where the window stays open, and the returned
    ``first`` is the next step's."""
    pos = (t1 - 1) % SPI_WINDOW + 1
    first = xp.where(violated & (first == 0), pos, first)
    closes = (pos == SPI_WINDOW) | done
    score = xp.where(closes, xp.where(first > 0, first, SPI_WINDOW), 0)
    return closes, score, xp.where(closes, 0, first)


def spi(score_sum, windows, axis: int | None = -1, xp: Any = jnp):
    """SPI from the summed scores and the count of closed windows (summed over ``axis``; None for
    scalars): ``score_sum / windows``, 0 where no window closed."""
    return xp.sum(score_sum, axis=axis) / xp.maximum(xp.sum(windows, axis=axis), 1)


def correction_rate(corrected_steps, steps, xp: Any = jnp):
    """Fraction of steps on which the safety layer changed the action."""
    return corrected_steps / xp.maximum(steps, 1)
