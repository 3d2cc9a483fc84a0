"""Random projection problems, degenerate ones included, and the reference solvers that check them.

Shared by the tests and ``benchmarks/projection.py``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

KINDS = ("random", "inside", "parallel", "duplicated", "redundant", "slab", "zero_rows", "empty")


class Instances(NamedTuple):
    u_hat: np.ndarray  # (n, d)
    A: np.ndarray  # (n, m, d)
    b: np.ndarray  # (n, m)
    lo: np.ndarray  # (n, d)
    hi: np.ndarray  # (n, d)
    kind: np.ndarray  # (n,) index into KINDS


def generate(rng: np.random.Generator, n: int, d: int, m: int, kinds=KINDS) -> Instances:
    """n problems with action dim d and m rows; the kinds cycle through ``kinds``.

    random: rows a ~ N(0, I) around a box point c with margins U(0, 1)·‖a‖; û ~ U(−2, 2)^d with the
    box [−1, 1]^d. The degenerate kinds start from that and then: inside (û is feasible), parallel
    (rows are positive multiples of one row), duplicated (rows repeated exactly), redundant (half the
    rows are implied by the others), slab (a row and its negation, half of them an equality),
    zero_rows (some rows 0·u ≤ b with b ≥ 0), empty (a row and its negation that exclude each other).
    """
    kind = np.arange(n) % len(kinds)
    kind = np.array([KINDS.index(kinds[k]) for k in kind])
    A = rng.normal(size=(n, m, d))
    c = rng.uniform(-0.6, 0.6, size=(n, d))
    margin = rng.uniform(0, 1, size=(n, m)) * np.linalg.norm(A, axis=-1)
    b = np.einsum("nmd,nd->nm", A, c) + margin
    u_hat = rng.uniform(-2, 2, size=(n, d))
    lo, hi = -np.ones((n, d)), np.ones((n, d))
    for i in range(n):
        k = KINDS[kind[i]]
        if k == "inside":
            u_hat[i] = c[i]
        elif k == "parallel" and m >= 2:
            A[i] = A[i, :1] * rng.uniform(0.2, 3.0, size=(m, 1))
            b[i] = A[i] @ c[i] + margin[i]
        elif k == "duplicated" and m >= 2:
            half = (m + 1) // 2
            A[i, half:] = A[i, : m - half]
            b[i, half:] = b[i, : m - half]
        elif k == "redundant" and m >= 2:
            half = (m + 1) // 2
            A[i, half:] = A[i, : m - half] * 2.0
            b[i, half:] = 2.0 * b[i, : m - half] + rng.uniform(0, 1, size=m - half)
        elif k == "slab" and m >= 2:
            A[i, 1] = -A[i, 0]
            b[i, 1] = -b[i, 0] + (0.0 if i % 2 else rng.uniform(0, 0.5))
        elif k == "zero_rows":
            z = rng.uniform(size=m) < 0.5
            A[i, z] = 0.0
            b[i, z] = np.abs(b[i, z])
        elif k == "empty" and m >= 2:
            A[i, 1] = -A[i, 0]
            b[i, 1] = -b[i, 0] - rng.uniform(0.1, 1.0)
    return Instances(u_hat, A, b, lo, hi, kind)


def daqp_solve(u_hat, A, b, lo, hi):
    """Reference solution by DAQP (exact dual active set): ``(u, lam_rows, lam_box, status)``,
    status ``"optimal"`` or ``"infeasible"``."""
    import daqp

    d = u_hat.shape[0]
    bupper = np.concatenate([hi, b])
    blower = np.concatenate([lo, np.full(b.shape, -1e30)])
    x, _, flag, info = daqp.solve(np.eye(d), -u_hat, np.ascontiguousarray(A), bupper, blower)
    if flag == 1:
        return np.asarray(x), np.asarray(info["lam"])[d:], np.asarray(info["lam"])[:d], "optimal"
    if flag == -1:
        return None, None, None, "infeasible"
    raise RuntimeError(f"daqp exit flag {flag}")


def least_violation(A, b, lo, hi):
    """Reference for infeasible sets: ``min_{u ∈ box} max_j (â_j u − b̂_j)`` (unit rows), by HiGHS."""
    from scipy.optimize import linprog

    norms = np.linalg.norm(A, axis=1)
    keep = norms > 0
    An, bn = A[keep] / norms[keep, None], b[keep] / norms[keep]
    d = A.shape[1]
    if An.shape[0] == 0:
        return -np.inf
    A_ub = np.hstack([An, -np.ones((An.shape[0], 1))])
    res = linprog(
        np.r_[np.zeros(d), 1.0], A_ub=A_ub, b_ub=bn, bounds=[*zip(lo, hi, strict=True), (None, None)], method="highs"
    )
    assert res.status == 0, res.message
    return res.fun
