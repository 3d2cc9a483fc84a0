"""Random draws of any shape, compiled as one-dimensional draws: the same numbers, cheaper programs.

``jax.random`` hashes each entry's flat index with threefry. For a draw of shape ``(n₁, …, n_k)``
it builds that index from k iotas in 64-bit arithmetic (two 32-bit halves), and on CPU the kernels
of a multi-dimensional draw site compile at up to three times the cost of a flat one's
(docs/measurements.md). The entries are the same numbers either way (entry ``i`` of the flat draw is entry
``unravel(i)`` of the shaped one; ``tests/test_draws.py`` checks both kinds here), so a run's
random streams do not change. Normal draws stay with ``jax.random``: their inverse error function,
fused into kernels of another shape, rounded differently in the last bit (a Hopper run changed).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike, DTypeLike

Array = jax.Array


def _size(shape: Sequence[int]) -> tuple[int, ...]:
    shape = tuple(int(n) for n in shape)
    if any(n < 0 for n in shape):
        raise ValueError(f"a draw's shape needs sizes ≥ 0, got {shape}")
    return shape


def _flat_bound(x: ArrayLike, shape: tuple[int, ...]) -> ArrayLike:
    """A bound of ``jax.random.uniform`` as the flat draw needs it: a scalar as it is, an array
    broadcast to ``shape`` and flattened (the same bound for the same entry)."""
    if jnp.ndim(x) == 0:
        return x
    return jnp.broadcast_to(x, shape).reshape(-1)


def uniform(
    key: Array, shape: Sequence[int], dtype: DTypeLike = float, minval: ArrayLike = 0.0, maxval: ArrayLike = 1.0
) -> Array:
    """``jax.random.uniform(key, shape, dtype, minval, maxval)``, entry for entry (bounds may be
    arrays that broadcast to ``shape``)."""
    shape = _size(shape)
    flat = jax.random.uniform(key, (math.prod(shape),), dtype, _flat_bound(minval, shape), _flat_bound(maxval, shape))
    return flat.reshape(shape)


def bits(key: Array, shape: Sequence[int], dtype: DTypeLike | None = None) -> Array:
    """``jax.random.bits(key, shape, dtype)``, entry for entry."""
    shape = _size(shape)
    return jax.random.bits(key, (math.prod(shape),), dtype).reshape(shape)
