"""The policy-space projection (eq 7-8, 36): against a dense solve of (C1)-(C2), Lemma 4's KL
bound, and the natural gradient on a linear-Gaussian policy whose KL is exactly quadratic."""

import functools

import clarabel
import hypothesis
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import strategies as st
from scipy import sparse

from cbfrl import safety


def _spd(rng, n, cond=50.0):
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return q @ np.diag(np.geomspace(1.0, cond, n)) @ q.T


def _solve(P, q, A, b, cones):
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-12
    sol = clarabel.DefaultSolver(sparse.csc_matrix(P), q, sparse.csc_matrix(A), b, cones, settings).solve()
    assert str(sol.status) in ("Solved", "AlmostSolved"), sol.status
    return np.array(sol.x)


def dense_c1_c2(mu1, mu2, H, delta, c):
    """(C1) as a second-order cone program, then (C2) with the trust region kept (a QP with one
    cone), by Clarabel on the explicit H; where no step within δ meets the constraint, the
    recovery problem ``max μ2ᵀx s.t. ½ xᵀHx ≤ δ``. Returns (half, step, recovered)."""
    n = len(mu1)
    L = np.linalg.cholesky(H)  # ½ xᵀHx ≤ δ  ⇔  ‖Lᵀx‖ ≤ √(2δ)
    A = np.vstack([np.zeros((1, n)), -L.T])
    b = np.concatenate([[np.sqrt(2 * delta)], np.zeros(n)])
    soc = clarabel.SecondOrderConeT(n + 1)
    half = _solve(np.zeros((n, n)), -mu1, A, b, [soc])
    best = _solve(np.zeros((n, n)), -mu2, A, b, [soc])  # the most the condition can gain within δ
    if c + mu2 @ best < 1e-9:
        return half, best, True
    # (C2): min ½ (x − x½)ᵀH(x − x½)  s.t.  c + μ2ᵀx ≥ 0, and where that leaves it, ½ xᵀHx ≤ δ
    step = _solve(H, -H @ half, -mu2[None, :], np.array([c]), [clarabel.NonnegativeConeT(1)])
    if 0.5 * step @ H @ step <= delta * (1 + 1e-9):
        return half, step, False
    rows = np.vstack([-mu2[None, :], A])
    step = _solve(H, -H @ half, rows, np.concatenate([[c], b]), [clarabel.NonnegativeConeT(1), soc])
    return half, step, False


@functools.cache
def _step_fn(n: int, metric: str = "kl"):
    """projected_step on an explicit H, jitted once per size; CG runs its full 4n iterations."""

    def fn(mu1, mu2, H, delta, c):
        hvp = lambda v: H @ v  # noqa: E731
        return safety.projected_step(mu1, mu2, hvp, delta, constraint=c, metric=metric, cg_iters=4 * n, cg_tol=0.0)

    return jax.jit(fn)


def test_conjugate_gradient_solves_spd_systems():
    rng = np.random.default_rng(0)
    H, g = _spd(rng, 20), rng.normal(size=20)
    x = safety.conjugate_gradient(lambda v: jnp.asarray(H) @ v, jnp.asarray(g), iters=60, tol=0.0)
    np.testing.assert_allclose(x, np.linalg.solve(H, g), rtol=1e-8, atol=1e-10)
    assert not np.any(safety.conjugate_gradient(lambda v: v, jnp.zeros(3)))
    with pytest.raises(ValueError, match="iters"):
        safety.conjugate_gradient(lambda v: v, jnp.ones(3), iters=0)


@pytest.mark.parametrize("form", ["paper", "pcpo"])
def test_step_equals_the_dense_solution_of_c1_c2(form):
    rng = np.random.default_rng(1 if form == "paper" else 2)
    active, cases = 0, set()
    for _ in range(60):
        n = int(rng.integers(2, 9))
        H, mu1, mu2 = _spd(rng, n), rng.normal(size=n), rng.normal(size=n)
        delta = float(rng.uniform(0.005, 0.05))
        c = 0.0 if form == "paper" else float(rng.normal(scale=0.3))
        res = _step_fn(n)(mu1, mu2, H, delta, c)
        half, step, recovered = dense_c1_c2(mu1, mu2, H, delta, c)
        np.testing.assert_allclose(res.reward_step, half, atol=1e-6 * np.linalg.norm(half))
        np.testing.assert_allclose(res.step, step, atol=1e-6 * np.linalg.norm(step) + 1e-9)
        assert (int(res.case) == 2) == recovered
        assert float(res.kl) <= delta * (1 + 1e-6)
        if not recovered:
            assert float(res.constraint) >= -1e-9
        active += bool(res.lam > 0)
        cases.add(int(res.case))
    assert 5 <= active <= 55  # both branches of the max in eq (36) were exercised
    # c = 0 never leaves the trust region (Lemma 4); a violated c exercises all three cases
    assert cases == ({0} if form == "paper" else {0, 1, 2})


def test_a_partial_reach_keeps_a_reward_step_where_pcpo_would_recover():
    """With reach r < 1 the violated condition asks for r √(2δ μ2ᵀH⁻¹μ2) at most: the step is
    the dense solution of (C2) with c relaxed to that, never a recovery, on the trust region's
    boundary where c was out of reach, and it raises the linearised condition by at least that
    much; with a reachable c it is PCPO's step unchanged."""
    rng = np.random.default_rng(9)
    cases = set()
    for _ in range(40):
        n = int(rng.integers(2, 8))
        H, mu1, mu2 = _spd(rng, n), rng.normal(size=n), rng.normal(size=n)
        delta, reach = float(rng.uniform(0.005, 0.05)), float(rng.uniform(0.2, 0.9))
        c = float(rng.choice([-200.0, rng.normal(scale=0.3)]))
        hvp = lambda v, H=H: H @ v  # noqa: E731
        res = safety.projected_step(mu1, mu2, hvp, delta, constraint=c, reach=reach, cg_iters=4 * n, cg_tol=0.0)
        g2 = mu2 @ np.linalg.solve(H, mu2)
        relaxed = max(c, -reach * np.sqrt(2 * delta * g2))
        _, step, recovered = dense_c1_c2(mu1, mu2, H, delta, relaxed)
        assert not recovered and int(res.case) != 2
        np.testing.assert_allclose(res.step, step, atol=1e-6 * np.linalg.norm(step) + 1e-9)
        assert float(res.kl) <= delta * (1 + 1e-6)
        assert mu2 @ np.asarray(res.step) >= -relaxed - 1e-7
        np.testing.assert_allclose(float(res.constraint), c + mu2 @ np.asarray(res.step), rtol=1e-6, atol=1e-9)
        cases.add(int(res.case))
    assert cases == {0, 1}
    with pytest.raises(ValueError, match="reach"):
        safety.projected_step(jnp.ones(2), jnp.ones(2), lambda v: v, 0.1, reach=0.0)


def test_a_huge_violation_gives_a_recovery_step_within_the_trust_region():
    """The case that broke Lemma 4 on real runs: c ≈ −200 where a δ-step moves the condition by
    about 1 (λ of eq (36) alone gave steps of KL 1e6-1e8 times δ)."""
    rng = np.random.default_rng(5)
    n = 6
    H, mu1, mu2 = _spd(rng, n, cond=1e3), rng.normal(size=n), rng.normal(size=n)
    res = _step_fn(n)(mu1, mu2, H, 0.01, -200.0)
    assert int(res.case) == 2 and float(res.kl) <= 0.01 * (1 + 1e-6)
    x2 = np.linalg.solve(H, mu2)
    np.testing.assert_allclose(res.step, np.sqrt(2 * 0.01 / (mu2 @ x2)) * x2, rtol=1e-6)
    unbounded = res.reward_step + float(res.lam) * x2
    assert 0.5 * unbounded @ H @ unbounded > 1e3 * 0.01  # eq (36) alone: far outside


@hypothesis.settings(max_examples=150, deadline=None)
@hypothesis.given(
    n=st.integers(2, 10),
    seed=st.integers(0, 2**31 - 1),
    log_c=st.floats(-6, 4),
    sign=st.sampled_from([-1.0, 1.0]),
    log_delta=st.floats(-4, -1),
    metric=st.sampled_from(["kl", "l2"]),
)
def test_property_every_step_stays_in_the_trust_region(n, seed, log_c, sign, log_delta, metric):
    rng = np.random.default_rng(seed)
    H = _spd(rng, n, cond=10 ** rng.uniform(0, 4))
    mu1, mu2 = rng.normal(size=n) * 10 ** rng.uniform(-3, 3), rng.normal(size=n) * 10 ** rng.uniform(-3, 3)
    delta, c = 10**log_delta, sign * 10**log_c
    res = _step_fn(n, metric)(mu1, mu2, H, delta, c)
    assert float(0.5 * res.step @ H @ res.step) <= delta * (1 + 1e-5)
    if int(res.case) != 2:
        assert float(c + mu2 @ res.step) >= -1e-6 * (abs(c) + 1)
    else:  # the recovery improves the condition as much as any step within δ can
        assert float(mu2 @ res.step) == pytest.approx(np.sqrt(2 * delta * mu2 @ np.linalg.solve(H, mu2)), rel=1e-5)


def test_line_search_accepts_by_the_measured_kl_and_condition():
    """A quadratic KL that is 4× its model: the full step (KL 4δ) is rejected, half of it (KL δ)
    accepted; a step that worsens both the surrogate and the condition is never accepted."""
    theta = jnp.zeros(2)
    step = jnp.array([1.0, 0.0])
    kl = lambda t: 2.0 * jnp.sum(t**2)  # noqa: E731
    surrogate = lambda t: t[0]  # noqa: E731
    res = safety.line_search(theta, step, kl, surrogate, lambda t: 0.0 * t[0], 0.5)
    assert float(res.alpha) == 0.5 and int(res.backtracks) == 1 and float(res.kl) == pytest.approx(0.5)
    worse = safety.line_search(theta, step, kl, lambda t: -t[0], lambda t: -t[0], 0.5)
    assert float(worse.alpha) == 0.0 and float(worse.kl) == 0.0 and int(worse.backtracks) == 11
    traded = safety.line_search(theta, step, kl, surrogate, lambda t: -t[0], 0.5)  # reward for condition
    assert float(traded.alpha) == 0.5 and float(traded.condition) == pytest.approx(-0.5)
    # recovering: the surrogate may fall, the condition must rise
    rec = safety.line_search(theta, step, kl, lambda t: -t[0], lambda t: t[0] - 1.0, 0.5, recovering=True)
    assert float(rec.alpha) == 0.5 and float(rec.condition) == pytest.approx(-0.5)
    with pytest.raises(ValueError, match="shrink"):
        safety.line_search(theta, step, kl, surrogate, surrogate, 0.5, shrink=1.0)


def test_lemma_4_the_projection_keeps_the_kl_within_delta():
    rng = np.random.default_rng(3)
    for _ in range(200):
        n = int(rng.integers(2, 12))
        H, mu1, mu2 = _spd(rng, n, cond=1e3), rng.normal(size=n), rng.normal(size=n)
        c = float(rng.exponential(0.05)) if rng.random() < 0.5 else 0.0  # θᵏ feasible
        res = _step_fn(n)(mu1, mu2, H, 0.01, c)
        assert float(res.kl) <= 0.01 * (1 + 1e-7)
        half_kl = 0.5 * res.reward_step @ H @ res.reward_step
        np.testing.assert_allclose(half_kl, 0.01, rtol=1e-7)  # the reward step fills the trust region


def test_natural_gradient_on_a_linear_gaussian_policy_and_the_l2_metric():
    """π_θ(a|s) = N(W s + b, σ²I): KL(π_θ ‖ π_θ') = ‖(W − W')s + b − b'‖² / 2σ² averaged over
    states, so the Fisher-vector product from autodiff is exact and the step's true KL is ½ΔᵀFΔ."""
    rng = np.random.default_rng(4)
    states = jnp.asarray(rng.normal(size=(64, 3)))
    sigma, d_a = 0.5, 2
    theta0 = jnp.asarray(rng.normal(size=(3 * d_a + d_a)))

    def mean(theta):
        W, b = theta[: 3 * d_a].reshape(d_a, 3), theta[3 * d_a :]
        return states @ W.T + b

    def kl(theta):
        return jnp.mean(jnp.sum((mean(theta0) - mean(theta)) ** 2, axis=-1)) / (2 * sigma**2)

    hvp = safety.kl_hvp(kl, theta0)
    F = jax.jacfwd(jax.grad(kl))(theta0)
    mu1, mu2 = jnp.asarray(rng.normal(size=theta0.shape)), jnp.asarray(rng.normal(size=theta0.shape))
    res = safety.projected_step(mu1, mu2, hvp, 0.02, cg_iters=40, cg_tol=0.0)
    np.testing.assert_allclose(
        F @ res.reward_step, np.sqrt(2 * 0.02 / (mu1 @ np.linalg.solve(F, mu1))) * mu1, rtol=1e-6
    )
    np.testing.assert_allclose(kl(theta0 + res.step), res.kl, rtol=1e-8)
    assert float(kl(theta0 + res.step)) <= 0.02 * (1 + 1e-8)
    # the Euclidean projection moves along μ2 itself
    l2 = safety.projected_step(mu1, mu2, hvp, 0.02, metric="l2", cg_iters=40, cg_tol=0.0)
    np.testing.assert_allclose(l2.reward_step, res.reward_step, rtol=1e-10)
    np.testing.assert_allclose(l2.step - l2.reward_step, l2.lam * mu2, rtol=1e-10, atol=1e-14)
    assert float(l2.constraint) >= -1e-9


def test_degenerate_gradients_and_bad_inputs():
    hvp = lambda v: v  # noqa: E731
    zero = safety.projected_step(jnp.zeros(3), jnp.ones(3), hvp, 0.1)
    assert not np.any(zero.step) and float(zero.lam) == 0
    free = safety.projected_step(jnp.array([1.0, 0.0]), jnp.zeros(2), hvp, 0.5)
    np.testing.assert_allclose(free.step, [1.0, 0.0])  # √(2δ) along μ1, nothing to project
    with pytest.raises(ValueError, match="delta"):
        safety.projected_step(jnp.ones(2), jnp.ones(2), hvp, 0.0)
    with pytest.raises(ValueError, match="mu1 and mu2"):
        safety.projected_step(jnp.ones(2), jnp.ones(3), hvp, 0.1)
    with pytest.raises(ValueError, match="metric"):
        safety.projected_step(jnp.ones(2), jnp.ones(2), hvp, 0.1, metric="fisher")
    with pytest.raises(ValueError, match="damping"):
        safety.kl_hvp(lambda t: jnp.sum(t**2), jnp.ones(2), damping=-1.0)
    jitted = jax.jit(lambda a, b, d: safety.projected_step(a, b, hvp, d).step)
    np.testing.assert_allclose(jitted(jnp.array([1.0, 0.0]), jnp.zeros(2), 0.5), [1.0, 0.0])


# ----------------------------------------------------------------------------------------------
# CPO and PCPO on an explicit H, against Clarabel


def dense_cpo(g, b, H, delta, c):
    """CPO's subproblem ``max gᵀx s.t. ½ xᵀHx ≤ δ, c + bᵀx ≤ 0`` as a second-order cone program;
    where it is infeasible, the recovery ``min bᵀx s.t. ½ xᵀHx ≤ δ``. Returns (step, recovered)."""
    n = len(g)
    L = np.linalg.cholesky(H)
    A = np.vstack([np.zeros((1, n)), -L.T])
    h = np.concatenate([[np.sqrt(2 * delta)], np.zeros(n)])
    soc = clarabel.SecondOrderConeT(n + 1)
    lowest = _solve(np.zeros((n, n)), b, A, h, [soc])  # the least cost within δ
    if c + b @ lowest > -1e-9 and c > 0:
        return lowest, True
    rows = np.vstack([b[None, :], A])
    step = _solve(np.zeros((n, n)), -g, rows, np.concatenate([[-c], h]), [clarabel.NonnegativeConeT(1), soc])
    trpo = _trust_region_step(g, H, delta)
    if c + b @ trpo <= 0:  # the cost constraint is slack: the KKT point of the trust region alone
        return trpo, False
    return step, False


def _trust_region_step(g, H, delta):
    """``max gᵀx s.t. ½ xᵀHx ≤ δ`` by its KKT conditions on the explicit H (a direct solve: a cone
    program's x is accurate only to about the square root of its gap on this problem)."""
    x = np.linalg.solve(H, g)
    return np.sqrt(2 * delta / (g @ x)) * x


def _kkt_residual(x, g, b, H, delta, c, recovered):
    """How far x is from a KKT point of CPO's subproblem (or of the recovery problem): the least
    residual of ``g − λHx − νb = 0`` over λ, ν ≥ 0 with complementary slackness, relative to ‖g‖."""
    if recovered:  # min bᵀx s.t. ½ xᵀHx ≤ δ: −b = λHx, the trust region active
        lam = -(b @ x) / (x @ H @ x)
        return np.linalg.norm(-b - lam * H @ x) / np.linalg.norm(b) + abs(0.5 * x @ H @ x - delta) / delta
    cols = [H @ x] if abs(0.5 * x @ H @ x - delta) < 1e-9 * delta else []
    cols += [b] if abs(c + b @ x) < 1e-9 * (1 + abs(c)) else []
    if not cols:
        return np.linalg.norm(g) / np.linalg.norm(g)
    M = np.stack(cols, axis=1)
    mult, *_ = np.linalg.lstsq(M, g, rcond=None)
    if np.any(mult < -1e-9):
        return np.inf
    return np.linalg.norm(g - M @ mult) / np.linalg.norm(g)


def dense_pcpo(g, b, H, delta, c, metric):
    """PCPO's two problems: ``max gᵀx s.t. ½ xᵀHx ≤ δ`` (its KKT point), then the projection
    ``min ½ (x − x½)ᵀL(x − x½) s.t. c + bᵀx ≤ 0`` (a QP, L = H or I)."""
    n = len(g)
    half = _trust_region_step(g, H, delta)
    M = H if metric == "kl" else np.eye(n)
    return _solve(M, -M @ half, b[None, :], np.array([-c]), [clarabel.NonnegativeConeT(1)])


@functools.cache
def _cost_fn(n: int, kind: str, metric: str = "kl"):
    def fn(g, b, H, delta, c):
        hvp = lambda v: H @ v  # noqa: E731
        if kind == "cpo":
            return safety.cpo_step(g, b, c, hvp, delta, cg_iters=4 * n)
        return safety.pcpo_step(g, b, c, hvp, delta, metric=metric, cg_iters=4 * n)

    return jax.jit(fn)


def _instances(seed: int, count: int):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        n = int(rng.integers(2, 9))
        H, g, b = _spd(rng, n), rng.normal(size=n), rng.normal(size=n)
        delta = float(rng.uniform(0.005, 0.05))
        # costs within, at and beyond what a δ-step can move: every case of CPO's
        reach = np.sqrt(2 * delta * b @ np.linalg.solve(H, b))
        c = float(rng.choice([-3.0, -0.5, 0.0, 0.5, 0.9, 3.0]) * reach * rng.uniform(0.8, 1.2))
        yield H, g, b, delta, c


def test_cpo_step_equals_the_dense_solution_in_every_case():
    """The closed form (the dual of CPO's subproblem) equals Clarabel's solution to 1e-6 on random
    instances: constraint slack (TRPO's step), binding from a feasible and from an infeasible
    start (the dual), and no feasible step (the recovery, ½ xᵀHx = δ along −H⁻¹b)."""
    cases = []
    for H, g, b, delta, c in _instances(7, 120):
        n = len(g)
        res = _cost_fn(n, "cpo")(g, b, H, delta, c)
        step, recovered = dense_cpo(g, b, H, delta, c)
        scale = np.linalg.norm(step)
        np.testing.assert_allclose(res.step, step, atol=1e-6 * scale + 1e-9)
        assert (int(res.case) == 2) == recovered
        assert _kkt_residual(np.asarray(res.step), g, b, H, delta, c, recovered) <= 1e-8
        assert float(res.kl) <= delta * (1 + 1e-6)
        if not recovered:
            assert float(res.cost) <= 1e-8 * (1 + abs(c))
        cases.append((int(res.case), c > 0))
    assert {(0, False), (1, False), (1, True), (2, True)} <= set(cases)


@pytest.mark.parametrize("metric", ["kl", "l2"])
def test_pcpo_step_equals_the_dense_solution_and_uses_h_inverse(metric):
    """PCPO's reward step and its projection (in H's norm or the Euclidean one) equal Clarabel's
    solutions to 1e-6, the projection both idle (the reward step already within the cost set)
    and active; and the step is not the one of ``H·x`` in place of ``H⁻¹``."""
    active = idle = 0
    for H, g, b, delta, c in _instances(8, 80):
        n = len(g)
        res = _cost_fn(n, "pcpo", metric)(g, b, H, delta, c)
        step = dense_pcpo(g, b, H, delta, c, metric)
        np.testing.assert_allclose(res.step, step, atol=1e-6 * np.linalg.norm(step) + 1e-9)
        assert float(res.cost) <= 1e-8 * (1 + abs(c))
        active, idle = active + int(res.case == 1), idle + int(res.case == 0)
        # the copied code's step: the "natural gradient" H g, scaled to δ in H's norm
        wrong = np.sqrt(2 * delta / (g @ H @ H @ H @ g)) * (H @ g)
        assert np.linalg.norm(np.asarray(res.step) - wrong) > 1e-3 * np.linalg.norm(wrong) or res.case == 1
    assert active >= 10 and idle >= 10


def test_cost_line_search_keeps_the_kl_and_the_cost():
    """CPO's backtracking: a step whose cost would rise beyond the allowance shrinks until it
    does not; a recovering step need not improve the surrogate; nothing acceptable: α = 0."""
    theta = jnp.zeros(2)
    kl = lambda t: 0.5 * jnp.sum(t**2)  # noqa: E731
    surrogate = lambda t: t[0]  # noqa: E731
    cost = lambda t: t[1]  # noqa: E731
    # inside the limit by 0.1: a step raising the cost by 0.4 is cut to α = 0.8^k with 0.4 α ≤ 0.1
    ls = safety.cost_line_search(theta, jnp.array([0.1, 0.4]), kl, surrogate, cost, jnp.asarray(-0.1), 1.0)
    assert 0.4 * float(ls.alpha) <= 0.1 and 0.4 * float(ls.alpha) / 0.8 > 0.1
    # over the limit: the cost may not rise at all, so a step that raises it is rejected
    ls = safety.cost_line_search(theta, jnp.array([1.0, 0.1]), kl, surrogate, cost, jnp.asarray(0.2), 10.0)
    assert float(ls.alpha) == 0.0
    # a recovery lowers the cost at some loss of surrogate: accepted
    step = jnp.array([-0.1, -0.5])
    ls = safety.cost_line_search(theta, step, kl, surrogate, cost, jnp.asarray(0.2), 1.0, recovering=True)
    assert float(ls.alpha) == 1.0 and float(ls.condition) == pytest.approx(-0.5)
    ls = safety.cost_line_search(theta, step, kl, surrogate, cost, jnp.asarray(0.2), 1.0)
    assert float(ls.alpha) == 0.0  # not recovering: the surrogate must not fall
