"""Validation shared by the configs: a field typed ``Literal[...]`` holds one of its values.

The values are read from the type hint itself, once per class, so a new option is one edit of
the hint (the CLI's choices come from the same hint through tyro).
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from typing import Any, Literal


@functools.cache
def _literal_fields(cls: type) -> tuple[tuple[str, tuple], ...]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        hint = hints.get(f.name)
        if typing.get_origin(hint) is Literal:
            out.append((f.name, typing.get_args(hint)))
    return tuple(out)


def one_of(values: tuple) -> str:
    """``"a, b or c"``."""
    words = [str(v) for v in values]
    return words[0] if len(words) == 1 else f"{', '.join(words[:-1])} or {words[-1]}"


def check_literals(obj: Any) -> None:
    """Raise a ValueError naming the first field of dataclass ``obj`` typed ``Literal[...]`` whose
    value is not one of the hint's, e.g. ``variant must be vanilla, projected or ensembled, got 'x'``."""
    for name, allowed in _literal_fields(type(obj)):
        value = getattr(obj, name)
        if value not in allowed:
            raise ValueError(f"{name} must be {one_of(allowed)}, got {value!r}")
