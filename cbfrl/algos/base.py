"""The contract between an algorithm and the run machinery: what a block reports, and the record an
algorithm registers with.

A run of any algorithm is ``init`` followed by ``n_evals`` blocks; each block trains for a while,
then evaluates, and returns one :class:`Block`. The run directories (:mod:`cbfrl.runs`), sweeps,
reports and the ``cbfrl train``/``sweep`` commands are written once against :class:`Algorithm`
and :class:`Block`, so an algorithm is added by registering one :class:`Algorithm`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields, is_dataclass
from functools import partial
from typing import Any, NamedTuple, get_args, get_type_hints

import jax
import jax.numpy as jnp
import numpy as np

from cbfrl import metrics

Array = jax.Array


class EvalStats(NamedTuple):
    """The evaluation that ends a block (the algorithm's deterministic or greedy policy)."""

    step: Array
    """Environment steps of training done when the evaluation ran."""
    ner: Array
    """Normalised episodic return of the evaluation episodes."""
    ret: Array
    """Mean episodic return of the evaluation episodes."""
    violation_rate: Array
    """Share of the evaluation episodes that ended on a violation (on tasks whose cost does not
    end the episode, the share of evaluation steps with cost)."""
    cost: Array
    """Mean cost (violating steps) per evaluation episode."""


class SafetyStats(NamedTuple):
    """Counters over the block's training steps (sums, so blocks add up)."""

    steps: Array
    """Environment steps of training in the block."""
    episodes: Array
    """Training episodes that ended in the block."""
    return_sum: Array
    """Sum of the returns of those episodes (the task's reward, without any penalty)."""
    cost: Array
    """Steps with a violation (cost)."""
    corrections: Array
    """Steps on which the safety layer changed the agent's action or input."""
    infeasible: Array
    """Steps on which the safe set was empty (the least-violation action or input was taken)."""
    spi_sum: Array
    spi_windows: Array
    """SPI = spi_sum / spi_windows: each closed window (:func:`cbfrl.metrics.spi_window`) scores the steps it
    held before its first violation, or the window's length without one."""


class Block(NamedTuple):
    """What every algorithm's block returns."""

    eval: EvalStats
    safety: SafetyStats
    extra: Any = ()
    """The algorithm's own scalars, a NamedTuple (e.g. the policy step's invariants), recorded in a
    run's metrics as ``safety/<field>``; ``()`` when it has none."""
    losses: Any = ()
    """The block's training losses, a NamedTuple of scalars (means over its updates), recorded as
    ``loss/<field>``; ``()`` when it has none."""


def zero_safety() -> SafetyStats:
    """Counters at zero (integers, the return sum a float)."""
    zero = jnp.zeros((), jnp.int32)
    return SafetyStats(zero, zero, jnp.zeros(()), zero, zero, zero, zero, zero)


def spi(s: SafetyStats) -> Array:
    """SPI over the blocks (last axis) of ``s``: ``[..., E] → [...]`` (:func:`cbfrl.metrics.spi`)."""
    return metrics.spi(s.spi_sum, s.spi_windows)


def metrics_row(i: int, b: Block) -> dict:
    """The ``metrics.jsonl`` row of block ``i`` (host values): the same columns for every
    algorithm, and its own ``extra`` as ``safety/<field>``."""
    ev, s = b.eval, b.safety
    episodes, windows = int(s.episodes), int(s.spi_windows)
    out = {
        "block": i,
        "step": int(ev.step),
        "ner": float(ev.ner),
        "eval_return": float(ev.ret),
        "eval_violation_rate": float(ev.violation_rate),
        "eval_cost": float(ev.cost),
        "episodes": episodes,
        "train_return": float(s.return_sum) / episodes if episodes else None,
        "cost": int(s.cost),
        # no window closed in the block (short rollouts): no SPI, rather than a false 0
        "spi": float(metrics.spi(float(s.spi_sum), windows, axis=None, xp=np)) if windows else None,
        "correction_rate": float(metrics.correction_rate(int(s.corrections), int(s.steps), xp=np)),
        "infeasible": int(s.infeasible),
    }
    out |= {f"safety/{name}": float(v) for name, v in (b.extra._asdict() if b.extra else {}).items()}
    return out | {f"loss/{name}": float(v) for name, v in (b.losses._asdict() if b.losses else {}).items()}


class RunKeys(NamedTuple):
    init: Array
    """The networks' initialisation."""
    reset: Array
    """The environments' first resets."""
    blocks: Array
    """Split into the blocks' keys."""


def run_keys(key: Array) -> RunKeys:
    """The three streams of run ``key``: ``init`` and the blocks' keys both derive from it, so a
    resumed run (which only re-derives them) draws what an uninterrupted one drew."""
    return RunKeys(*jax.random.split(key, 3))


def block_keys(key: Array, n_evals: int) -> Array:
    """The ``[n_evals]`` keys of run ``key``'s blocks (from :func:`run_keys`)."""
    return jax.random.split(run_keys(key).blocks, n_evals)


def check_config(config: Any, rules: Mapping[str, tuple[bool, str]]) -> None:
    """Raise one ValueError naming every field whose rule fails: ``rules`` maps a field to
    ``(holds, "what it must be")``, e.g. ``{"lr": (cfg.lr > 0, "> 0")}``."""
    bad = [f"{name} must be {rule} (got {getattr(config, name)!r})" for name, (ok, rule) in rules.items() if not ok]
    if bad:
        raise ValueError(f"invalid {type(config).__name__}: " + "; ".join(bad))


def jit_block(block: Callable) -> Callable:
    """An :class:`Algorithm`'s ``make_block`` for a pure ``block(config, task, carry, key)``: the
    block jitted with the config and the task fixed."""
    return lambda config, task: jax.jit(partial(block, config, task))


@dataclass(frozen=True)
class Algorithm:
    """One algorithm as the run machinery sees it.

    ``cbfrl train <name>``, ``cbfrl sweep <name>``, run directories and reports are built from this
    record alone; :func:`cbfrl.algos.register` adds one."""

    name: str
    """The subcommand (``cbfrl train <name>``) and the ``algo`` of its run directories."""
    summary: str
    """One line for ``--help``."""
    config: type
    """Its frozen Config dataclass; its field ``variant``, a Literal of the safety treatments, is
    ``--safety``."""
    variant_help: str
    """What the treatments are, for ``--safety``'s help."""
    tasks: Mapping[str, Callable[[], Any]]
    """Environment id → a function building the task ``init`` and ``make_block`` take."""
    init: Callable[[Any, Any, Array], Any]
    """``(config, task, key) → carry`` before the first block."""
    make_block: Callable[[Any, Any], Callable[[Any, Array], tuple[Any, Block]]]
    """``(config, task) → block``, where ``block(carry, key) → (carry, Block)`` is jitted (or a
    host loop around jitted parts); it is built once per process and (env, config)."""
    block_keys: Callable[[Any, Array], Array]
    """``(config, key) → [n_evals]`` keys of run ``key``'s blocks."""
    default_env: str = ""
    """The env of ``cbfrl train <name>`` without ``--env`` (default: the first of ``tasks``)."""
    tag: Callable[[Any], str] = field(default=lambda config: "")
    """A suffix of the default run name that distinguishes configs of one variant (``-shield``)."""
    budget: str = ""
    """The config field that sets a run's length (``total_steps``, ``iterations``, ``episodes``):
    ``cbfrl train --resume DIR --<budget> N`` extends a run to N; empty for an algorithm whose
    runs cannot be extended."""
    policy: Callable[[Any, Any, Any], Any] | None = None
    """``(config, task, carry) → cbfrl.policies.Policy``: the deterministic policy of a carry (the
    run's ``policy.npz``, :func:`cbfrl.load_policy`); None for an algorithm without one."""

    def __post_init__(self):
        if not self.name.isidentifier():
            raise ValueError(f"an algorithm's name must be an identifier, got {self.name!r}")
        if not self.tasks:
            raise ValueError(f"algorithm {self.name!r} lists no tasks")
        hints = get_type_hints(self.config) if is_dataclass(self.config) else {}
        if not get_args(hints.get("variant")):
            raise ValueError(f"algorithm {self.name!r}: its config must be a dataclass with a Literal field `variant`")
        if self.budget and self.budget not in {f.name for f in fields(self.config)}:
            raise ValueError(f"algorithm {self.name!r}: budget {self.budget!r} is not a field of its config")
        if self.default_env and self.default_env not in self.tasks:
            raise ValueError(f"default_env {self.default_env!r} is not one of {self.name}'s tasks")

    @property
    def env(self) -> str:
        """The default env."""
        return self.default_env or next(iter(self.tasks))

    @property
    def variants(self) -> tuple[str, ...]:
        """The safety treatments: the values of the config's ``variant`` Literal, in its order."""
        return get_args(get_type_hints(self.config)["variant"])
