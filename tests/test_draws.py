"""cbfrl.draws: the flat draws are jax.random's shaped draws, entry for entry, so the runs that use
them keep their random streams."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cbfrl import draws

SHAPES = [(), (5,), (7, 3), (4, 2, 3), (2, 0, 3), (125, 4, 3)]


def _same(a, b):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("shape", SHAPES)
def test_same_numbers_as_jax_random(shape):
    key = jax.random.key(3)
    _same(draws.uniform(key, shape), jax.random.uniform(key, shape))
    _same(draws.uniform(key, shape, jnp.float32, -0.5, 2.0), jax.random.uniform(key, shape, jnp.float32, -0.5, 2.0))
    _same(draws.bits(key, shape), jax.random.bits(key, shape))
    _same(draws.bits(key, shape, jnp.uint8), jax.random.bits(key, shape, jnp.uint8))


def test_array_bounds_float64_jit_and_vmap():
    key = jax.random.key(0)
    lo, hi = jnp.array([-1.0, 0.0, 2.0]), jnp.array([1.0, 5.0, 2.5])
    _same(draws.uniform(key, (6, 3), minval=lo, maxval=hi), jax.random.uniform(key, (6, 3), minval=lo, maxval=hi))
    with jax.enable_x64(True):
        _same(draws.uniform(key, (3, 4), jnp.float64), jax.random.uniform(key, (3, 4), jnp.float64))
    keys = jax.random.split(key, 4)
    ours = jax.jit(jax.vmap(lambda k: draws.uniform(k, (2, 3))))(keys)
    _same(ours, jax.vmap(lambda k: jax.random.uniform(k, (2, 3)))(keys))


def test_bad_shape():
    with pytest.raises(ValueError, match="sizes ≥ 0"):
        draws.uniform(jax.random.key(0), (3, -1))
