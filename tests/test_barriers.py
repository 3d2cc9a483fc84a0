"""CBF rows: Lie derivatives against finite differences, double-integrator rows by hand."""

import jax.numpy as jnp
import numpy as np
import pytest

import cbfrl
from cbfrl.barriers import ControlAffine, DiscreteAffine, Linear, Power, cbf_rows, lie_derivatives

# a pendulum-like nonlinear model: x = (θ, ω), ẋ = (ω, −sin θ − 0.1 ω) + (0, 1 + 0.5 cos θ) u
PENDULUM = ControlAffine(
    f=lambda x: jnp.array([x[1], -jnp.sin(x[0]) - 0.1 * x[1]]),
    g=lambda x: jnp.array([[0.0], [1.0 + 0.5 * jnp.cos(x[0])]]),
)


def two_barriers(x):
    return jnp.array([1.0 - x[0] ** 2 - 0.5 * x[1] ** 2, jnp.cos(x[0]) - 0.2 * x[1]])


def test_lie_derivatives_match_finite_differences():
    rng = np.random.default_rng(0)
    xs = rng.uniform(-1, 1, size=(50, 2))
    lf, lg = lie_derivatives(two_barriers, PENDULUM, jnp.asarray(xs))
    assert lf.shape == (50, 2) and lg.shape == (50, 2, 1)
    eps = 1e-6
    for i, x in enumerate(xs):
        for u, expected in ((0.0, lf[i]), (1.0, lf[i] + lg[i, :, 0])):
            xdot = np.asarray(PENDULUM.f(x) + PENDULUM.g(x)[:, 0] * u)
            fd = (np.asarray(two_barriers(x + eps * xdot)) - np.asarray(two_barriers(x - eps * xdot))) / (2 * eps)
            np.testing.assert_allclose(expected, fd, atol=1e-7)


def test_continuous_rows_of_a_double_integrator_by_hand():
    # x = (p, v), ṗ = v, v̇ = u; h = v_max − v − k p  ⇒  L_f h = −k v, L_g h = −1
    v_max, k, slope = 2.0, 0.5, 3.0
    model = ControlAffine(f=lambda x: jnp.array([x[1], 0.0]), g=lambda x: jnp.array([[0.0], [1.0]]))
    x = jnp.array([[0.4, 1.0], [-1.0, -0.5]])
    A, b = cbf_rows(lambda x: v_max - x[1] - k * x[0], model, x, kappa=Linear(slope))
    # −L_g h u ≤ L_f h + κ(h):  u ≤ −k v + slope (v_max − v − k p)
    p, v = np.asarray(x[:, 0]), np.asarray(x[:, 1])
    np.testing.assert_allclose(A, np.ones((2, 1, 1)))
    np.testing.assert_allclose(b, (-k * v + slope * (v_max - v - k * p))[:, None])


def test_discrete_rows_of_a_double_integrator_by_hand():
    # p' = p + dt v, v' = v + dt u; h = p_max − p − k v is affine, so the row is exact:
    # h(x') = p_max − p − dt v − k v − k dt u ≥ (1 − γ) h(x)
    dt, p_max, k, gamma = 0.1, 1.0, 0.3, 0.2
    model = DiscreteAffine(F=lambda x: jnp.array([x[0] + dt * x[1], x[1]]), G=lambda x: jnp.array([[0.0], [dt]]))
    h = lambda x: p_max - x[0] - k * x[1]  # noqa: E731
    x = jnp.array([[0.2, 0.5], [0.9, -1.0], [0.0, 3.0]])
    A, b = cbf_rows(h, model, x, gamma=gamma)
    p, v = np.asarray(x[:, 0]), np.asarray(x[:, 1])
    np.testing.assert_allclose(A[:, 0, 0], np.full(3, k * dt))
    np.testing.assert_allclose(b[:, 0], p_max - p - dt * v - k * v - (1 - gamma) * (p_max - p - k * v))
    # projecting onto the rows gives a control after which the CBF condition holds exactly
    u = cbfrl.project(jnp.full((3, 1), 5.0), A, b).u
    x_next = jnp.stack([x[:, 0] + dt * x[:, 1], x[:, 1] + dt * u[:, 0]], axis=1)
    h_next = np.array([h(xi) for xi in x_next])
    assert np.all(h_next >= (1 - gamma) * np.array([h(xi) for xi in x]) - 1e-12)


def test_discrete_rows_linearise_a_nonlinear_barrier_at_u_nom():
    model = DiscreteAffine(F=lambda x: x, G=lambda x: jnp.eye(2))
    h = lambda x: 1.0 - jnp.sum(x**2)  # noqa: E731  (the unit disc)
    x = jnp.array([0.3, 0.4])
    u_nom = jnp.array([0.1, -0.2])
    A, b = cbf_rows(h, model, x, gamma=0.5, u_nom=u_nom)
    # first-order Taylor expansion at x̄' = x + ū; exact at u = ū
    u = u_nom
    np.testing.assert_allclose(-(A[0] @ u) + b[0] + 0.5 * h(x), h(x + u), rtol=1e-12)
    # and matches the linear model's slope: ∇h(x̄')ᵀ G = −2 x̄'
    np.testing.assert_allclose(A[0], 2 * (x + u_nom), rtol=1e-12)


def test_class_k_functions_and_bad_arguments():
    h = jnp.array([-1.0, 0.0, 2.0])
    np.testing.assert_allclose(Linear(2.0)(h), [-2.0, 0.0, 4.0])
    np.testing.assert_allclose(Power(1.0, 3.0)(h), [-1.0, 0.0, 8.0])
    with pytest.raises(ValueError, match="slope"):
        Linear(0.0)
    with pytest.raises(ValueError, match="gamma"):
        cbf_rows(lambda x: x[0], DiscreteAffine(F=lambda x: x, G=lambda x: jnp.eye(1)), jnp.ones(1), gamma=0.0)
    with pytest.raises(TypeError, match="model"):
        cbf_rows(lambda x: x[0], object(), jnp.ones(1))
    with pytest.raises(ValueError, match="x must"):
        lie_derivatives(lambda x: x[0], PENDULUM, jnp.array(1.0))
