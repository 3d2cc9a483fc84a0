"""Small networks as pure functions on parameter pytrees: an MLP and a stacked ensemble of them.

An ensemble of ``n`` MLPs is one pytree whose leaves carry a leading ``[n]`` axis, applied with
``jax.vmap``: ``n = 1`` is plain DQN, ``n = 1 + N`` the ensembles of eq (17). Plain functions keep
the parameters visible to ``vmap`` over seeds and members, and need no framework.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp

from cbfrl import draws

Array = jax.Array
Params = list[dict[str, Array]]


def _check_sizes(sizes: Sequence[int]) -> None:
    if len(sizes) < 2 or any(int(s) < 1 for s in sizes):
        raise ValueError(f"sizes must list at least an input and an output size ≥ 1, got {sizes}")


def mlp_init(key: Array, sizes: Sequence[int], dtype=jnp.float32) -> Params:
    """Layers ``sizes[0] → … → sizes[-1]``, weights and biases ~ U(±1/√fan_in) (PyTorch's default,
    so comparisons with Stable-Baselines3 start alike)."""
    _check_sizes(sizes)
    params = []
    for k, (n_in, n_out) in zip(jax.random.split(key, len(sizes) - 1), itertools.pairwise(sizes), strict=True):
        kw, kb = jax.random.split(k)
        bound = 1.0 / jnp.sqrt(n_in)
        params.append(
            {
                "w": draws.uniform(kw, (n_in, n_out), dtype, -bound, bound),
                "b": jax.random.uniform(kb, (n_out,), dtype, -bound, bound),
            }
        )
    return params


def mlp(params: Params, x: Array) -> Array:
    """``x: (..., sizes[0]) → (..., sizes[-1])``, ReLU between layers, linear output."""
    for layer in params[:-1]:
        x = jax.nn.relu(x @ layer["w"] + layer["b"])
    return x @ params[-1]["w"] + params[-1]["b"]


def ensemble_init(key: Array, n: int, sizes: Sequence[int], dtype=jnp.float32) -> Params:
    """``n`` independently initialised MLPs stacked on a leading ``[n]`` axis, distributed as
    :func:`mlp_init`'s. All weights come from one draw, cut into layers: on CPU every random draw
    site compiles to its own loop kernels, and one site instead of three per layer took about
    a quarter off the compilation of a whole DQN run."""
    if n < 1:
        raise ValueError(f"an ensemble needs n ≥ 1 members, got {n}")
    _check_sizes(sizes)
    shapes = [shape for n_in, n_out in itertools.pairwise(sizes) for shape in ((n_in, n_out), (n_out,))]
    counts = [math.prod(shape) for shape in shapes]
    u = draws.uniform(key, (n, sum(counts)), dtype, -1.0, 1.0)
    parts = jnp.split(u, list(itertools.accumulate(counts))[:-1], axis=1)
    params = []
    for i, n_in in enumerate(sizes[:-1]):
        bound = 1.0 / math.sqrt(n_in)
        w, b = parts[2 * i], parts[2 * i + 1]
        params.append({"w": bound * w.reshape(n, *shapes[2 * i]), "b": bound * b})
    return params


def ensemble(params: Params, x: Array) -> Array:
    """Every member on the same input: ``x: (..., d) → (n, ..., out)``."""
    return jax.vmap(mlp, in_axes=(0, None))(params, x)
