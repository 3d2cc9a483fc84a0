"""The algorithms and their registry. Each algorithm is one :class:`cbfrl.algos.base.Algorithm`
record (its config, its tasks, ``init`` and one evaluation block); a run directory
(:mod:`cbfrl.runs`), ``cbfrl train``, ``cbfrl sweep`` and ``cbfrl report`` find it here by name.
"""

from __future__ import annotations

from cbfrl.algos import base, dqn, po, qlearning

ALGORITHMS: dict[str, base.Algorithm] = {a.name: a for a in (dqn.ALGORITHM, po.ALGORITHM, qlearning.ALGORITHM)}
"""The algorithms ``cbfrl train`` and ``cbfrl sweep`` know, by name (:func:`register` adds one)."""


def register(algorithm: base.Algorithm) -> None:
    """Make ``algorithm`` known to run directories, ``cbfrl train``/``sweep`` (in this process:
    a sweep on the process or Ray backend needs the registration in the module its workers
    import) and reports."""
    if not isinstance(algorithm, base.Algorithm):
        raise TypeError(f"register takes a cbfrl.algos.base.Algorithm, got {type(algorithm).__name__}")
    if ALGORITHMS.get(algorithm.name, algorithm) is not algorithm:
        raise ValueError(f"an algorithm named {algorithm.name!r} is already registered")
    ALGORITHMS[algorithm.name] = algorithm


def algorithm(name: str) -> base.Algorithm:
    """The registered algorithm of that name (a ValueError naming the known ones otherwise)."""
    if name not in ALGORITHMS:
        raise ValueError(f"algo must be one of {sorted(ALGORITHMS)}, got {name!r}")
    return ALGORITHMS[name]
