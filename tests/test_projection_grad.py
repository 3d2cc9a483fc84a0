"""The projection's derivative (a custom JVP from the KKT system, so reverse mode too) against
central finite differences, on both solver paths, batched, single and under vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cbfrl
from tests.qp_instances import generate
from tests.test_projection import PATHS, projector

# every dispatch family: no rows, one dimension (an interval), one row without and with the box,
# and the active-set method at the paper's sizes and beyond
FAMILIES = [(3, 0), (1, 1), (1, 5), (2, 1), (2, 4), (2, 16), (3, 1), (4, 32), (6, 1), (6, 8), (8, 20)]
# the closed forms (no rows, d = 1, one row) do not depend on the solver path: the second path
# (the JAX solver, where the kernel is the first) is measured on the active-set families only
CASES = [(PATHS[0], d, m) for d, m in FAMILIES]
CASES += [(path, d, m) for path in PATHS[1:] for d, m in [(2, 4), (6, 8), (8, 20)]]
ONE_PROBLEM = [(1, 5), (2, 1), (3, 1), (4, 32), (8, 20)]
ONE_PROBLEM_CASES = [(PATHS[0], d, m) for d, m in ONE_PROBLEM]
ONE_PROBLEM_CASES += [(path, d, m) for path in PATHS[1:] for d, m in [(4, 32), (8, 20)]]
EPS = 1e-6


def random_problems(seed: int, n: int, d: int, m: int) -> list[np.ndarray]:
    inst = generate(np.random.default_rng(seed), n, d, m, kinds=("random",))
    return [inst.u_hat, inst.A, inst.b, inst.lo, inst.hi]


def stable(project, args, tangents) -> np.ndarray:
    """The problems whose active set and bounds are the same at x ± EPS·t: finite differences
    measure the derivative only there (a random problem is non-degenerate, but one may sit within
    EPS of a change of active set)."""

    def pattern(sign):
        x = [jnp.asarray(a + sign * EPS * t) for a, t in zip(args, tangents, strict=True)]
        out = project(*x)
        at_bound = (np.abs(np.asarray(out.u) - x[3]) < 1e-9) | (np.abs(np.asarray(out.u) - x[4]) < 1e-9)
        return np.concatenate([np.asarray(out.active), at_bound], axis=-1)

    return (pattern(1) == pattern(-1)).all(axis=-1) & (pattern(0) == pattern(1)).all(axis=-1)


def central_difference(f, args, tangents):
    plus = f(*[jnp.asarray(a + EPS * t) for a, t in zip(args, tangents, strict=True)])
    minus = f(*[jnp.asarray(a - EPS * t) for a, t in zip(args, tangents, strict=True)])
    return (np.asarray(plus) - np.asarray(minus)) / (2 * EPS)


@pytest.mark.parametrize(("path", "d", "m"), CASES)
def test_jvp_of_a_batch_matches_central_differences(path, d, m):
    project = projector(path)
    rng = np.random.default_rng(d * 100 + m)
    args = random_problems(d * 100 + m, 64, d, m)
    tangents = [rng.normal(size=a.shape) for a in args]
    keep = stable(project, args, tangents)
    assert keep.sum() >= 56, "most random problems are away from a change of active set"

    def f(*x):
        out = project(*x)
        return jnp.concatenate([out.u, out.correction[:, None]], axis=1)

    primal, tangent = jax.jvp(f, [jnp.asarray(a) for a in args], [jnp.asarray(t) for t in tangents])
    fd = central_difference(f, args, tangents)
    np.testing.assert_allclose(np.asarray(tangent)[keep], fd[keep], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(primal), np.asarray(f(*[jnp.asarray(a) for a in args])))
    if m:  # the rows move the point: the derivative is not that of the box alone
        assert np.abs(np.asarray(tangent)[:, :d] - np.where(np.abs(args[0]) < 1, tangents[0], 0)).max() > 1e-3


@pytest.mark.parametrize(("path", "d", "m"), ONE_PROBLEM_CASES)
def test_grad_of_one_problem_matches_central_differences_in_every_argument(path, d, m):
    # reverse mode (the transposed JVP) against directional differences, 3 random directions in
    # each argument: ⟨∇_k loss, t⟩ = (loss(x_k + εt) − loss(x_k − εt)) / 2ε
    project = projector(path)
    rng = np.random.default_rng(7 * d + m)
    measured = 0
    for seed in range(3):
        args = [a[0] for a in random_problems(1000 * d + 10 * m + seed, 1, d, m)]
        c = rng.normal(size=d)

        def loss(*x, c=c):
            out = project(*x)
            return out.u @ c + out.correction

        grads = jax.grad(loss, argnums=range(5))(*[jnp.asarray(a) for a in args])
        one = lambda *x: project(*(jnp.asarray(v)[None] for v in x))  # noqa: E731
        for k, (a, g) in enumerate(zip(args, grads, strict=True)):
            for _ in range(3):
                t = [np.zeros_like(x) for x in args]
                t[k] = rng.normal(size=a.shape)
                if not stable(one, args, t).all():
                    continue  # within EPS of a change of active set: not measured
                want = central_difference(loss, args, t)
                got = float(np.sum(np.asarray(g) * t[k]))
                np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6, err_msg=f"argument {k}")
                measured += 1
    assert measured >= 40, f"only {measured} of 45 directions measured"


@pytest.mark.parametrize("path", PATHS)
def test_grad_under_vmap_and_jit_equals_one_problem_at_a_time(path):
    project = projector(path)
    args = random_problems(5, 16, 4, 6)

    def loss(*x):
        return jnp.sum(project(*x).u ** 2)

    batched = jax.jit(jax.vmap(jax.grad(loss, argnums=(0, 1, 2))))(*[jnp.asarray(a) for a in args])
    for i in range(16):
        one = jax.grad(loss, argnums=(0, 1, 2))(*[jnp.asarray(a[i]) for a in args])
        for got, want in zip(batched, one, strict=True):
            np.testing.assert_allclose(np.asarray(got)[i], np.asarray(want), rtol=1e-10, atol=1e-12)


def test_unbounded_problem_and_halfspace_closed_form_have_the_textbook_derivative():
    # u* = û − (a·û − b)⁺/‖a‖² a: where the row is active, du*/dû = I − a aᵀ/‖a‖²
    a = np.array([[1.0, 2.0, -0.5]])
    u_hat = np.array([1.0, 1.0, 1.0])
    b = np.array([0.5])
    jac = jax.jacobian(lambda x: cbfrl.project(x, jnp.asarray(a), jnp.asarray(b)).u)(jnp.asarray(u_hat))
    np.testing.assert_allclose(np.asarray(jac), np.eye(3) - a.T @ a / (a @ a.T), atol=1e-12)
    # inside the set the projection is the identity
    jac = jax.jacobian(lambda x: cbfrl.project(x, jnp.asarray(a), jnp.asarray(b) + 10).u)(jnp.asarray(u_hat))
    np.testing.assert_allclose(np.asarray(jac), np.eye(3), atol=0)


@pytest.mark.parametrize("path", PATHS)
def test_an_empty_set_gives_a_zero_tangent_and_a_degenerate_one_a_finite_one(path):
    project = projector(path)
    # empty: a row and its negation that exclude each other; the least-violation point is held
    A = jnp.asarray([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]])
    b = jnp.asarray([-0.5, -0.5, 0.2])
    u_hat = jnp.asarray([0.3, 0.9])
    out = project(u_hat, A, b, -1.0, 1.0)
    assert not bool(out.feasible)
    jac = jax.jacobian(lambda x: project(x, A, b, -1.0, 1.0).u)(u_hat)
    np.testing.assert_array_equal(np.asarray(jac), 0.0)
    # degenerate: a row duplicated (dependent active rows): one of the one-sided derivatives, finite
    A = jnp.asarray([[1.0, 1.0], [1.0, 1.0], [2.0, 2.0]])
    b = jnp.asarray([0.0, 0.0, 0.0])
    jac = jax.jacobian(lambda x: project(x, A, b, -1.0, 1.0).u)(jnp.asarray([0.5, 0.2]))
    np.testing.assert_allclose(np.asarray(jac), np.eye(2) - np.full((2, 2), 0.5), atol=1e-9)
