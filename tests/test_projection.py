"""The projector against a trusted solver (DAQP) and an LP (HiGHS), plus its invariants.

The general case has two solvers, the C++ kernel (on CPU, where it builds) and the pure-JAX one
(elsewhere, and the fallback): the accuracy tests run both.
"""

import os
import warnings
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import cbfrl
from cbfrl import _native
from tests.qp_instances import KINDS, daqp_solve, generate, least_violation

FAMILIES = [(1, 1), (1, 5), (2, 1), (2, 4), (2, 16), (3, 1), (4, 32), (6, 1), (6, 8), (8, 20)]
FAMILIES += [pytest.param(8, 32, marks=pytest.mark.slow)]  # (42 s: the largest, beyond the paper's sizes)
N_INSTANCES = 10_000


def _solver_paths() -> list[str]:
    if _native.available():
        return ["native", "jax"]
    if os.environ.get("CBFRL_REQUIRE_NATIVE"):  # CI: the kernel must build there
        raise RuntimeError("CBFRL_REQUIRE_NATIVE is set but the C++ projection kernel is unavailable")
    warnings.warn("the C++ projection kernel is unavailable: only the JAX solver is tested", stacklevel=1)
    return ["jax"]


PATHS = _solver_paths()


def projector(path: str):
    """``cbfrl.project`` on the C++ kernel ("native", where it builds) or the JAX solver."""
    return partial(cbfrl.project, solver="auto" if path == "native" else "jax")


def project_each(*args) -> dict:
    """``cbfrl.project(*args)`` on every solver path."""
    out = {}
    for path in PATHS:
        project = projector(path)
        out[path] = project(*args)
    return out


def check_against_reference(inst, results: dict, *, boxed=True):
    """For each result: |u − u_ref| ≤ 1e-6, violation ≤ 1e-9, KKT with DAQP's multipliers,
    infeasibility agreement and, for infeasible sets, the least-violation value against an LP.
    The references are solved once for all results."""
    n, _, d = inst.A.shape
    lo = inst.lo if boxed else np.full((n, d), -np.inf)
    hi = inst.hi if boxed else np.full((n, d), np.inf)
    refs = [daqp_solve(inst.u_hat[i], inst.A[i], inst.b[i], lo[i], hi[i]) for i in range(n)]
    lp = {i: least_violation(inst.A[i], inst.b[i], lo[i], hi[i]) for i in range(n) if refs[i][3] != "optimal"}
    for path, res in results.items():
        u = np.asarray(res.u)
        worst_u, worst_viol, worst_kkt = 0.0, 0.0, 0.0
        for i, (u_ref, lam, lam_box, status) in enumerate(refs):
            where = f"{path}: instance {i} ({KINDS[inst.kind[i]]})"
            if status == "optimal":
                assert bool(res.feasible[i]), f"{where} is feasible"
                worst_u = max(worst_u, np.abs(u[i] - u_ref).max())
                viol = np.max(inst.A[i] @ u[i] - inst.b[i], initial=0.0)
                worst_viol = max(worst_viol, viol)
                # stationarity and complementarity of our u with the reference multipliers
                stat = u[i] - inst.u_hat[i] + inst.A[i].T @ lam + lam_box
                comp = np.abs(lam * (inst.A[i] @ u[i] - inst.b[i])).max(initial=0.0)
                worst_kkt = max(worst_kkt, np.abs(stat).max(), comp)
            else:
                assert not bool(res.feasible[i]), f"{where} is infeasible"
                norms = np.linalg.norm(inst.A[i], axis=1)
                keep = norms > 0
                ours = np.max((inst.A[i][keep] @ u[i] - inst.b[i][keep]) / norms[keep], initial=-np.inf)
                assert ours <= lp[i] + 1e-6, f"{where}: max violation {ours} vs LP optimum {lp[i]}"
                assert np.all(u[i] >= lo[i] - 1e-12) and np.all(u[i] <= hi[i] + 1e-12)
            assert np.all(np.isfinite(u[i]))
        assert worst_u <= 1e-6, (path, worst_u)
        assert worst_viol <= 1e-9, (path, worst_viol)
        assert worst_kkt <= 1e-6, (path, worst_kkt)
    return len(lp)


@pytest.mark.parametrize(("d", "m"), FAMILIES)
def test_matches_daqp_on_random_and_degenerate_instances(d, m):
    rng = np.random.default_rng(100 * d + m)
    inst = generate(rng, N_INSTANCES, d, m)
    results = project_each(inst.u_hat, inst.A, inst.b, inst.lo, inst.hi)
    n_infeasible = check_against_reference(inst, results)
    # the empty kind (and some random draws) must actually exercise the infeasible path
    assert n_infeasible >= (N_INSTANCES // len(KINDS) if m >= 2 else 0)
    for res in results.values():  # the record is consistent with u
        np.testing.assert_allclose(res.correction, np.linalg.norm(np.asarray(res.u) - inst.u_hat, axis=1), atol=1e-12)
        assert res.active.shape == (N_INSTANCES, m)


@pytest.mark.parametrize(("d", "m"), [(2, 1), (3, 1), (2, 4), (6, 8)])
def test_matches_daqp_without_a_box(d, m):
    rng = np.random.default_rng(7 * d + m)
    inst = generate(rng, 2_000, d, m, kinds=("random", "inside", "parallel", "duplicated", "empty"))
    check_against_reference(inst, project_each(inst.u_hat, inst.A, inst.b), boxed=False)


def test_least_violation_leaves_out_zero_rows():
    """A zero row with b < 0 holds for no u; the least-violation point minimises the largest
    violation of the other rows (a regression: the zero row's constant violation was kept in the
    lifted problem, so the other rows could violate up to it)."""
    A = np.array([[[1.0, 0.0], [-1.0, 0.0], [0.0, 0.0], [0.0, 1.0]]])
    b = np.array([[-0.5, -0.5, -3.0, 0.2]])
    u_hat = np.array([[0.8, 0.9]])
    ref = least_violation(A[0], b[0], -np.ones(2), np.ones(2))
    assert ref > 0  # rows 0 and 1 exclude each other: u_0 ≤ −0.5 and u_0 ≥ 0.5
    for path, res in project_each(u_hat, A, b, -1.0, 1.0).items():
        u = np.asarray(res.u)[0]
        assert not bool(res.feasible[0]), path
        keep = [0, 1, 3]
        assert np.max(A[0, keep] @ u - b[0, keep]) <= ref + 1e-9, (path, u)
        # t* = 0.5 at u_0 = 0; then nearest û with every row relaxed by t*: u_1 ≤ 0.2 + 0.5
        np.testing.assert_allclose(u, [0.0, 0.7], atol=1e-9)


def test_zero_rows_and_box_only():
    u_hat = np.array([[2.0, -3.0], [0.5, 0.5]])
    res = cbfrl.project(u_hat, np.zeros((2, 0, 2)), np.zeros((2, 0)), -1.0, 1.0)
    np.testing.assert_array_equal(res.u, [[1.0, -1.0], [0.5, 0.5]])
    assert bool(res.feasible.all())
    # a zero row with b < 0 can never hold: infeasible, u still in the box and finite
    res = cbfrl.project(u_hat, np.zeros((2, 1, 2)), -np.ones((2, 1)), -1.0, 1.0)
    assert not bool(res.feasible.any())
    np.testing.assert_array_equal(res.violation, [1.0, 1.0])


def test_halfspace_closed_form_numbers():
    # argmin ‖u − (1, 2)‖² s.t. (3, 4)·u ≤ 5 = (7/25, 26/25)
    u = cbfrl.project_halfspace(jnp.array([1.0, 2.0]), jnp.array([3.0, 4.0]), 5.0)
    np.testing.assert_allclose(u, [7 / 25, 26 / 25], rtol=0, atol=1e-15)
    res = cbfrl.project(np.array([1.0, 2.0]), np.array([[3.0, 4.0]]), np.array([5.0]))
    np.testing.assert_allclose(res.u, [7 / 25, 26 / 25], atol=1e-15)
    np.testing.assert_allclose(res.correction, np.hypot(1 - 7 / 25, 2 - 26 / 25), atol=1e-15)
    assert bool(res.active[0])


@pytest.mark.parametrize("path", PATHS)
def test_idempotent_and_batched_equals_looped(path):
    rng = np.random.default_rng(3)
    inst = generate(rng, 64, 3, 6, kinds=("random", "parallel", "duplicated", "slab"))
    project = projector(path)
    res = project(inst.u_hat, inst.A, inst.b, inst.lo, inst.hi)
    again = project(res.u, inst.A, inst.b, inst.lo, inst.hi)
    np.testing.assert_allclose(again.u, res.u, atol=1e-12)
    np.testing.assert_allclose(again.correction, 0, atol=1e-12)
    for i in range(16):
        for convert in (jnp.asarray, np.asarray):  # jitted and host (DAQP) single-problem paths
            one = project(*(convert(x[i]) for x in inst[:5]))
            np.testing.assert_allclose(one.u, res.u[i], atol=1e-12)
            assert one.u.shape == (3,) and one.feasible.shape == () and one.active.shape == (6,)
            np.testing.assert_array_equal(one.active, res.active[i])


@pytest.mark.parametrize("path", PATHS)
def test_broadcasting_and_large_batches_in_chunks(path):
    rng = np.random.default_rng(4)
    n = cbfrl.projection.CHUNK + 37  # more than one chunk, not a multiple of it
    A = rng.normal(size=(4, 2))
    b = rng.uniform(0.1, 1, size=4)
    u_hat = rng.normal(size=(n, 2)) * 2
    project = projector(path)
    res = project(u_hat, A, b, -1.0, 1.0)  # one constraint set shared by the batch
    assert res.u.shape == (n, 2)
    ref = project(u_hat[-50:], np.broadcast_to(A, (50, 4, 2)), np.broadcast_to(b, (50, 4)), -1.0, 1.0)
    np.testing.assert_allclose(res.u[-50:], ref.u, atol=1e-14)
    nested = project(u_hat[:12].reshape(3, 4, 2), A, b, -1.0, 1.0)
    np.testing.assert_allclose(nested.u.reshape(12, 2), res.u[:12], atol=1e-14)


@pytest.mark.parametrize("path", PATHS)
def test_inside_jit_and_vmap(path):
    A, b = jnp.array([[1.0, 1.0]]), jnp.array([1.0])
    project = projector(path)
    f = jax.jit(jax.vmap(lambda u: project(u, A, b, -1.0, 1.0).u))
    u = f(jnp.array([[1.0, 1.0], [0.0, 0.0]]))
    np.testing.assert_allclose(u, [[0.5, 0.5], [0.0, 0.0]], atol=1e-15)
    # the general solver under vmap of a batch and jit: the same points as one batched call
    inst = generate(np.random.default_rng(6), 24, 3, 5, kinds=("random", "empty"))
    args = tuple(jnp.asarray(x.reshape(4, 6, *x.shape[1:])) for x in inst[:5])
    mapped = jax.jit(jax.vmap(lambda *a: project(*a)))(*args)
    flat = project(*inst[:5])
    np.testing.assert_allclose(mapped.u.reshape(24, 3), flat.u, atol=1e-12)
    np.testing.assert_array_equal(mapped.feasible.reshape(24), flat.feasible)
    assert not bool(flat.feasible.all())  # the least-violation path ran too


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"u_hat": [np.nan, 0.0]}, "u_hat"),
        ({"A": [[np.inf, 0.0]]}, "A"),
        ({"b": [np.nan]}, "b"),
        ({"b": [-np.inf]}, "b"),
        ({"lo": [0.0, 2.0], "hi": [1.0, 1.0]}, "lo > hi"),
        ({"lo": [np.nan, 0.0]}, "lo"),
        ({"A": [[1.0, 0.0, 0.0]]}, "A"),
        ({"b": [1.0, 2.0]}, "b"),
        ({"hi": [1.0, 1.0, 1.0]}, "hi"),
        ({"u_hat": np.zeros((3, 2)), "A": np.zeros((2, 1, 2)), "b": np.zeros((2, 1))}, "broadcast"),
        ({"u_hat": np.zeros(0), "A": np.zeros((1, 0)), "b": np.zeros(1)}, "u_hat"),
    ],
)
def test_bad_inputs_raise_value_error_naming_the_argument(kwargs, name):
    args = {"u_hat": [0.0, 0.0], "A": [[1.0, 0.0]], "b": [1.0], "lo": -1.0, "hi": 1.0} | kwargs
    with pytest.raises(ValueError, match=name):
        cbfrl.project(**args)


@pytest.mark.parametrize("path", PATHS)
def test_under_jit_a_bad_value_says_so_instead_of_returning_a_point(path):
    """The values the eager checks refuse cannot be inspected under ``jit``: each such problem
    comes back NaN and not feasible, and the others of its batch as they would be alone."""
    project = jax.jit(projector(path))
    good = {"u_hat": [0.9, 0.0], "A": [[1.0, 1.0]], "b": [0.5], "lo": [-1.0, -1.0], "hi": [1.0, 1.0]}
    cases = [
        {"u_hat": [np.nan, 0.0]},
        {"u_hat": [np.inf, 0.0]},
        {"A": [[np.inf, 1.0]]},
        {"A": [[np.nan, 1.0]]},
        {"b": [np.nan]},
        {"b": [-np.inf]},
        {"lo": [0.2, -1.0], "hi": [0.1, 1.0]},
        {"lo": [np.nan, -1.0]},
    ]
    batch = [good | c for c in cases] + [good]
    args = [jnp.asarray([p[k] for p in batch]) for k in ("u_hat", "A", "b", "lo", "hi")]
    res = project(*args)
    assert np.all(np.isnan(res.u[:-1])) and np.all(np.isnan(res.correction[:-1]))
    assert not np.any(res.feasible[:-1]) and not np.any(res.active[:-1])
    alone = cbfrl.project(*(np.asarray(good[k]) for k in ("u_hat", "A", "b", "lo", "hi")))
    np.testing.assert_allclose(res.u[-1], alone.u, atol=1e-6)
    assert bool(res.feasible[-1]) and float(res.violation[-1]) <= 1e-6
    b_open = project(*args[:2], jnp.full_like(args[2], jnp.inf), *args[3:])  # b = +inf: a row left out
    assert bool(b_open.feasible[-1]) and np.allclose(b_open.u[-1], good["u_hat"])


def test_single_host_problem_from_mixed_inputs():
    # lists, ints and float32 arrays mixed in one call: float32 wins only when nothing is wider
    res = cbfrl.project(np.array([1.0, 2.0], np.float32), [[3, 4]], [5.0])
    np.testing.assert_allclose(res.u, [7 / 25, 26 / 25], rtol=1e-6)
    assert res.u.dtype == np.float64
    res = cbfrl.project(np.array([1.0, 2.0], np.float32), np.array([[3, 4]], np.float32), np.float32([5]))
    assert res.u.dtype == np.float32
    # read-only and non-contiguous arrays (np.asarray of a JAX array is read-only)
    A = np.array([[3.0, 0.0, 4.0]])[:, ::2]
    args = [np.array([1.0, 2.0]), A, np.array([5.0])]
    for x in args:
        x.flags.writeable = False
    np.testing.assert_allclose(cbfrl.project(*args).u, [7 / 25, 26 / 25])


HOST_PATHS = ["kernel", "daqp"] if _native.available() else ["daqp"]


@pytest.mark.parametrize("host", HOST_PATHS)
@pytest.mark.parametrize(("d", "m"), [(1, 1), (1, 5), (2, 0), (2, 1), (2, 4), (3, 6), (8, 20)])
def test_single_host_problem_equals_the_batched_record(host, d, m, monkeypatch):
    """One numpy problem (the wrapper's path: the kernel's single-problem entry, or DAQP where the
    kernel is not built) returns the batched call's record, infeasible sets included (they take
    the general path)."""
    if host == "daqp":
        monkeypatch.setattr(_native, "one", lambda: None)
    kinds = ("random", "parallel", "duplicated", "slab", "zero_rows", "empty")
    inst = generate(np.random.default_rng(d * 100 + m), 40, d, m, kinds=kinds)
    batched = cbfrl.project(*(jnp.asarray(x) for x in inst[:5]))
    for i in range(40):
        one = cbfrl.project(*(x[i] for x in inst[:5]))
        assert one.u.dtype == np.float64
        np.testing.assert_allclose(one.u, batched.u[i], atol=1e-9)
        np.testing.assert_allclose(one.correction, batched.correction[i], atol=1e-9)
        np.testing.assert_allclose(one.violation, batched.violation[i], atol=1e-9)
        assert bool(one.feasible) == bool(batched.feasible[i])
        if bool(one.feasible):  # solved on the host (an empty set takes the general path)
            assert isinstance(one.u, np.ndarray)
            np.testing.assert_array_equal(one.active, batched.active[i])
    assert bool(batched.feasible.any())
    assert m < 2 or not bool(batched.feasible.all())  # ("empty" needs two rows)


@pytest.mark.parametrize("host", HOST_PATHS)
def test_infinite_b_is_a_row_left_out_on_every_path(host, monkeypatch):
    """b = +inf leaves its row out, as ±inf in lo/hi leaves a bound out: on the host path, the
    jitted one, and each closed form (one row, one action dimension, no rows left)."""
    if host == "daqp":
        monkeypatch.setattr(_native, "one", lambda: None)
    rng = np.random.default_rng(11)
    for d, m, boxed in [(1, 3, True), (2, 1, False), (2, 1, True), (3, 4, True), (3, 4, False), (6, 8, True)]:
        u_hat = rng.normal(size=d) * 3
        A = rng.normal(size=(m, d))
        b = rng.uniform(0.1, 1, size=m)
        gone = np.arange(m) % 2 == 0  # rows left out
        lo, hi = (-1.0, 1.0) if boxed else (None, None)
        b_inf = np.where(gone, np.inf, b)
        ref = daqp_solve(u_hat, A[~gone], b[~gone], *(np.full(d, v) for v in ((-1, 1) if boxed else (-np.inf, np.inf))))
        for args in [(u_hat, A, b_inf), tuple(map(jnp.asarray, (u_hat, A, b_inf)))]:
            res = cbfrl.project(*args, lo, hi)
            np.testing.assert_allclose(res.u, ref[0], atol=1e-9, err_msg=f"{d, m, boxed}")
            assert bool(res.feasible) and float(res.violation) <= 1e-12
            assert not np.asarray(res.active)[gone].any()
    with pytest.raises(ValueError, match="-inf"):
        cbfrl.project(np.zeros(2), np.eye(2), np.array([1.0, -np.inf]))


@pytest.mark.parametrize("path", PATHS)
def test_float32_inputs_stay_float32_and_accurate(path):
    rng = np.random.default_rng(5)
    inst = generate(rng, 500, 2, 4, kinds=("random",))
    project = projector(path)
    res = project(*(x.astype(np.float32) for x in inst[:5]))
    assert res.u.dtype == jnp.float32
    ref = project(*inst[:5])
    np.testing.assert_allclose(res.u, ref.u, atol=1e-4)


@pytest.mark.parametrize("path", PATHS)
def test_float32_with_a_far_row_of_large_b_keeps_the_box_and_flags_infeasibility(path):
    """A regression: in float32 a tolerance scaled by every right-hand side (here 797, from a row
    far from binding) accepted a point 6.5 outside the box as feasible. Measured on the
    intersection's QP (43): the box and rows 0 and 4 have no common point."""
    u_hat = np.array([2.6562262, 0.9391582], np.float32)
    A = np.array(
        [[5.4564757, 6.624228], [8.956476, -11.941511], [5.4564757, 34.785423], [0.0, 0.055], [0.0, -0.055],
         [0.1, 0.0], [-0.1, 0.0]], np.float32
    )  # fmt: skip
    b = np.array([-48.540474, 51.885456, 797.47137, 1.6168977, -0.1168977, 8.8219547, 6.1780453], np.float32)
    lo, hi = np.full(2, -5.0, np.float32), np.full(2, 5.0, np.float32)
    ref = least_violation(A.astype(np.float64), b.astype(np.float64), lo.astype(np.float64), hi.astype(np.float64))
    assert ref > 0  # the reference LP: no feasible point
    for args in [(u_hat, A, b, lo, hi), tuple(jnp.asarray(x) for x in (u_hat, A, b, lo, hi))]:
        project = projector(path)
        res = project(*args)
        assert not bool(res.feasible)
        u = np.asarray(res.u)
        assert np.all(u >= lo) and np.all(u <= hi)
        norms = np.linalg.norm(A, axis=1)
        assert np.max((A @ u - b) / norms) <= ref + 1e-3  # the least-violation point, to float32
    # and with row 0 relaxed the problem is feasible and solved exactly
    b_ok = b.copy()
    b_ok[0] = -10.0
    project = projector(path)
    res = project(jnp.asarray(u_hat), jnp.asarray(A), jnp.asarray(b_ok), jnp.asarray(lo), jnp.asarray(hi))
    u_ref, _, _, status = daqp_solve(*(x.astype(np.float64) for x in (u_hat, A, b_ok, lo, hi)))
    assert status == "optimal" and bool(res.feasible)
    np.testing.assert_allclose(res.u, u_ref, atol=1e-4)


# ---------------------------------------------------------------------------------------------
# property-based invariants

# a few shapes only: each new (d, m) compiles the projector once
problems = st.sampled_from([1, 2, 4]).flatmap(
    lambda d: st.tuples(
        hnp.arrays(np.float64, d, elements=st.floats(-3, 3)),
        st.sampled_from([0, 3, 6]).flatmap(lambda m: hnp.arrays(np.float64, (m, d), elements=st.floats(-2, 2))),
        st.floats(0.1, 2.0),
        st.integers(0, 2**31 - 1),
    )
)


@settings(max_examples=300, deadline=None)
@given(problems)
def test_invariants(problem):
    """Feasible problems: u is feasible, and no sampled feasible point is closer to û (the
    variational inequality (û − u)·(y − u) ≤ 0 of a projection); idempotence; box respected."""
    u_hat, A, half_width, seed = problem
    rng = np.random.default_rng(seed)
    c = rng.uniform(-0.5, 0.5, size=u_hat.shape) * half_width
    b = A @ c + rng.uniform(0, 1, size=A.shape[0])  # c is feasible, so the set is non-empty
    lo, hi = -half_width, half_width
    # jax arrays take the jitted solver (its C++ kernel, or the JAX one), a single numpy problem
    # the host (DAQP) path: all exact
    for convert, path in [*((jnp.asarray, p) for p in PATHS), (np.asarray, PATHS[0])]:
        project = projector(path)
        res = project(convert(u_hat), convert(A), convert(b), lo, hi)
        u = np.asarray(res.u)
        assert bool(res.feasible)
        assert float(res.violation) <= 1e-9
        assert np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)
        ys = rng.uniform(lo, hi, size=(64, u.size))
        ys = ys[np.all(ys @ A.T <= b, axis=1)] if A.size else ys
        for y in np.vstack([ys, c[None]]):
            assert (u_hat - u) @ (y - u) <= 1e-9 * (1 + np.abs(u_hat).max())
        project = projector(path)
        again = project(convert(u), convert(A), convert(b), lo, hi)
        np.testing.assert_allclose(again.u, u, atol=1e-10)


# ---------------------------------------------------------------------------------------------
# discrete actions


def test_safe_argmax_picks_best_safe_action_and_flags_empty_sets():
    q = jnp.array([[3.0, 2.0, 1.0], [3.0, 2.0, 1.0], [0.0, 5.0, 4.0]])
    safe = jnp.array([[False, True, True], [True, True, True], [False, False, False]])
    violation = jnp.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.5, 2.0, 0.5]])
    out = cbfrl.safe_argmax(q, safe, violation)
    np.testing.assert_array_equal(out.action, [1, 0, 2])  # empty set: least violation, then best q
    np.testing.assert_array_equal(out.feasible, [True, True, False])
    np.testing.assert_array_equal(out.corrected, [True, False, True])
    # without a violation measure the empty set falls back to the unconstrained argmax
    np.testing.assert_array_equal(cbfrl.safe_argmax(q, safe).action, [1, 0, 1])
    np.testing.assert_array_equal(cbfrl.safe_mask(violation), safe | (violation <= 0))


def test_safe_argmax_checks_shapes():
    with pytest.raises(ValueError, match="same shape"):
        cbfrl.safe_argmax(jnp.zeros((2, 3)), jnp.ones((2, 4), bool))
    with pytest.raises(ValueError, match="violation"):
        cbfrl.safe_argmax(jnp.zeros(3), jnp.ones(3, bool), jnp.zeros(4))


# ---------------------------------------------------------------------------------------------
# the C++ kernel's build


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("boxed", [True, False])
@pytest.mark.parametrize(("d", "m"), [(2, 4), (3, 5), (6, 8), (8, 20), (9, 3)])
def test_kernel_batch_equals_one_problem_at_a_time_bit_for_bit(d, m, boxed, dtype):
    """A batch runs in the kernel's vector lanes (several problems side by side, where the build
    has them), a problem alone in the one-problem loop: the same arithmetic, so the same bits and
    the same infeasibility flags, on every kind of instance. The kernel is called directly: XLA's
    own preprocessing (the least-violation problem's rows) may round differently per shape."""
    if PATHS == ["jax"]:
        pytest.skip("no C++ compiler here")
    from cbfrl import _active_set

    inst = generate(np.random.default_rng(d * 100 + m), 67, d, m)  # 67: whole lane groups and a rest
    lo, hi = inst.lo.copy(), inst.hi.copy()
    if boxed:
        lo[:, -1], hi[:, -1] = -np.inf, np.inf  # as in the least-violation problem: t unbounded
    else:
        lo[:], hi[:] = -np.inf, np.inf
    u_hat, A, b, lo, hi = (jnp.asarray(x, dtype) for x in (inst.u_hat, inst.A, inst.b, lo, hi))
    from cbfrl import _qp

    tol = _qp._tolerance(u_hat.T)
    solve = jax.jit(lambda *x: _active_set.solve(*x, boxed, True))
    u, infeasible = solve(u_hat, A, b, lo, hi, tol)
    assert u.dtype == dtype and bool(jnp.any(infeasible)) and not bool(jnp.all(infeasible))
    for i in range(len(u_hat)):
        one, flag = solve(*(x[i : i + 1] for x in (u_hat, A, b, lo, hi, tol)))
        np.testing.assert_array_equal(np.asarray(one[0]), np.asarray(u[i]), err_msg=f"problem {i}")
        assert bool(flag[0]) == bool(infeasible[i])


def test_numpy_batch_on_the_host_equals_the_jitted_path():
    """A float64 numpy batch is solved on the host (no copy into XLA's buffers): the jitted path's
    points bit for bit and its feasibility; the empty sets' least-violation points from the
    jitted path on those problems alone (XLA's preprocessing of the lifted rows rounds per
    shape, as it does between two batch sizes on the jitted path); the record computed in C
    agrees to the last bits; numpy arrays of the batch's shape."""
    if PATHS == ["jax"]:
        pytest.skip("no C++ compiler here")
    inst = generate(np.random.default_rng(11), 600, 6, 8)  # every kind, empty sets included
    shape = (20, 30)
    args = [x.reshape(*shape, *x.shape[1:]) for x in inst[:5]]
    host = cbfrl.project(*args)
    jitted = cbfrl.project(*(jnp.asarray(x) for x in args))
    for name in ("u", "correction", "violation", "feasible", "active"):
        assert type(getattr(host, name)) is np.ndarray and getattr(host, name).shape == getattr(jitted, name).shape
    assert host.u.dtype == np.float64 and host.feasible.dtype == bool and host.active.dtype == bool
    assert not host.feasible.all() and host.feasible.any()
    np.testing.assert_array_equal(host.feasible, np.asarray(jitted.feasible))
    np.testing.assert_array_equal(host.u[host.feasible], np.asarray(jitted.u)[host.feasible])
    np.testing.assert_allclose(host.u, np.asarray(jitted.u), rtol=0, atol=1e-8)
    ok = host.feasible
    for name in ("violation", "correction"):
        ours, theirs = getattr(host, name), np.asarray(getattr(jitted, name))
        np.testing.assert_allclose(ours[ok], theirs[ok], rtol=0, atol=1e-14, err_msg=name)
        np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-8, err_msg=name)
    assert (host.active[ok] == np.asarray(jitted.active)[ok]).mean() > 0.999
    # shared rows and scalar bounds broadcast over the batch, as on the jitted path
    shared = cbfrl.project(inst.u_hat[:50], inst.A[0], inst.b[0], -1.0, 1.0)
    np.testing.assert_array_equal(
        shared.u,
        np.asarray(
            cbfrl.project(jnp.asarray(inst.u_hat[:50]), jnp.asarray(inst.A[0]), jnp.asarray(inst.b[0]), -1.0, 1.0).u
        ),
    )


def test_a_stalled_helper_is_taken_over_and_the_points_are_the_same():
    """A batch is cut into chunks that helper threads solve from their own copies; when a helper is
    held up (here it pauses 20 ms before each chunk, as one descheduled by other processes would),
    the caller solves its chunk itself instead of waiting, and the helper's result is dropped. The
    points are those of one thread alone, bit for bit, on the host entry and in the jitted call.
    (A helper that starts after the caller has claimed every chunk has nothing to stall on: the
    batch is large enough that one starts in time, and up to three calls are made until one has.)"""
    if PATHS == ["jax"]:
        pytest.skip("no C++ compiler here")
    inst = generate(np.random.default_rng(5), 16384, 8, 20, kinds=("random",))
    args = tuple(inst[:5])
    import cbfrl.host_projection as P

    threads = P.usable_cpus
    try:
        P.usable_cpus = lambda: 1
        alone = cbfrl.project(*args)
        P.usable_cpus = lambda: 4  # the caller and three helpers, whatever this machine has
        before = _native.takeovers(20_000)
        for _ in range(3):
            host = cbfrl.project(*args)
            np.testing.assert_array_equal(host.u, alone.u)
            np.testing.assert_array_equal(host.feasible, alone.feasible)
            np.testing.assert_array_equal(host.active, alone.active)
            if _native.takeovers(20_000) > before:
                break
        jitted = jax.jit(lambda *x: cbfrl.project(*x).u)(*(jnp.asarray(x) for x in args))
        taken = _native.takeovers(0) - before
    finally:
        P.usable_cpus = threads
        _native.takeovers(0)
    assert taken >= 1  # the callers did take chunks over
    np.testing.assert_array_equal(np.asarray(jitted), np.asarray(cbfrl.project(*(jnp.asarray(x) for x in args)).u))
    np.testing.assert_array_equal(np.asarray(jitted)[alone.feasible], alone.u[alone.feasible])


def _fake_compiles(monkeypatch) -> list[list[str]]:
    """The kernel's compiles recorded instead of run (each writes an empty library); other
    commands (the compiler's version, its macros) run as they are. Returns the recorded commands."""
    import subprocess

    run, commands = subprocess.run, []

    def record(cmd, *args, **kwargs):
        if "-o" not in cmd:
            return run(cmd, *args, **kwargs)
        commands.append(cmd)
        open(cmd[cmd.index("-o") + 1], "wb").close()
        return subprocess.CompletedProcess(cmd, 0, "", "")

    monkeypatch.setattr(_native.subprocess, "run", record)
    return commands


def test_kernel_compiled_for_the_host_instruction_set(tmp_path, monkeypatch):
    """x86-64-v3 exactly where the compiler finds all of it on the host; the flag is part of the
    library's key (a machine without the instructions builds its own), and no build fuses a
    multiply and an add."""
    if PATHS == ["jax"]:
        pytest.skip("no C++ compiler here")
    import subprocess

    cxx = _native.compiler()
    probe = subprocess.run(
        [cxx, "-march=native", "-dM", "-E", "-x", "c++", "-"], input="", capture_output=True, text=True
    )
    defined = {line.split()[1] for line in probe.stdout.splitlines() if line.startswith("#define ")}
    assert _native.host_has_v3(cxx) == (probe.returncode == 0 and {"__AVX2__", "__FMA__", "__BMI2__"} <= defined)
    monkeypatch.setenv("CBFRL_CACHE_DIR", str(tmp_path))
    commands, compiles = _fake_compiles(monkeypatch), {}
    for has in (True, False):
        monkeypatch.setattr(_native, "host_has_v3", lambda cxx, has=has: has)
        compiles[has] = (_native.build(), commands[-1])
    assert compiles[True][0] != compiles[False][0]
    assert _native.V3 in compiles[True][1] and _native.V3 not in compiles[False][1]
    assert all("-ffp-contract=off" in cmd for _, cmd in compiles.values())


def test_one_kernel_build_serves_every_virtual_environment(tmp_path, monkeypatch):
    """The library's key holds the FFI headers' contents, not their folder: the same headers
    under another environment's path find the library already built (no compile), changed headers
    do not."""
    if PATHS == ["jax"]:
        pytest.skip("no C++ compiler here")
    import shutil

    monkeypatch.setenv("CBFRL_CACHE_DIR", str(tmp_path / "cache"))
    compiles = _fake_compiles(monkeypatch)
    first = _native.build()
    other = tmp_path / "other-venv" / "include"
    shutil.copytree(jax.ffi.include_dir(), other)
    monkeypatch.setattr(jax.ffi, "include_dir", lambda: str(other))
    assert _native.build() == first and len(compiles) == 1
    header = next(other.rglob("*.h"))
    header.write_bytes(header.read_bytes() + b"\n// changed\n")
    assert _native.build() != first and len(compiles) == 2


def test_kernel_builds_into_a_fresh_cache_atomically(tmp_path, monkeypatch):
    if PATHS == ["jax"]:
        pytest.skip("no C++ compiler here")
    monkeypatch.setenv("CBFRL_CACHE_DIR", str(tmp_path))
    lib = _native.build()
    assert lib.parent == tmp_path and lib.stat().st_size > 0
    assert not list(tmp_path.glob(".*.so"))  # the temporary file was renamed into place
    assert _native.build() == lib  # a second call reads the cache


def test_kernel_unavailable_falls_back_with_a_warning(tmp_path, monkeypatch):
    monkeypatch.setenv("CBFRL_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    with pytest.warns(RuntimeWarning, match="pure-JAX solver"):
        assert _native._load() is False
    monkeypatch.setenv("CBFRL_NATIVE", "0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _native._load() is False  # switched off: no build, no warning
