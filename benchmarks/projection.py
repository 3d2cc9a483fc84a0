"""Race cbfrl.project against clarabel, daqp, osqp and quadprog in one run.

    python benchmarks/projection.py [--batches 1 64 4096 65536] [--ref-problems 2000] [--single-only]

The problem: ``argmin ‖u − û‖² s.t. A u ≤ b, −1 ≤ u ≤ 1`` for (action dim d, rows m), instances of
the "random" kind of ``tests/qp_instances.py`` (rows through a box point with margins, û ~ U(−2, 2)^d,
so the box and several rows are active). The references solve one problem per Python call, on
inputs built before the clock starts, reusing their workspaces where the API allows (DAQP: the
faster of ``Model.update`` and ``daqp.solve``; OSQP ``update``); each is timed on up to
``--ref-problems`` problems of the batch and reported per problem. Ours is one call on the whole
batch from numpy as a user makes it (validation and the solve; with the kernel built, a float64
numpy batch, like a single problem, is solved on the host by the C++ kernel, without a copy into
JAX's buffers; compilation excluded, done once before), and once more from arrays already on the
device ("on-device": the jitted call, as inside a training loop). On CPU the general case runs in
the C++ kernel; "jax" is the same call on the pure-JAX solver (the path elsewhere). Speed-up: the fastest reference's
time per problem over ours. Errors are max |u − u_daqp| over the timed problems. Float64.

Then one problem at a time, as a Gymnasium wrapper meets it: ``cbfrl.project`` on one numpy
problem against ``daqp.solve`` on the same problem (its inputs built before the clock starts), and
the per-step overhead of ``cbfrl.SafetyFilter`` (filtered step minus the bare env step, on an env
whose step costs nothing and rows that cost nothing, so only the filter is timed), each as a ratio
to DAQP's call. The three are timed in rounds, interleaved, best round counted (the machine is
shared and noisy).
"""

from __future__ import annotations

import argparse
import sys
import time
from functools import partial
from pathlib import Path

import gymnasium as gym
import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cbfrl  # noqa: E402
from cbfrl import _native  # noqa: E402
from cbfrl.envs import intersection  # noqa: E402
from cbfrl.wrappers import SafetyFilter  # noqa: E402
from tests.qp_instances import Instances, generate  # noqa: E402

FAMILIES = [(1, 1), (2, 4), (2, 16), (6, 8), (8, 20)]


def intersection_instances(n: int, seed: int = 0) -> Instances:
    """QP (43) of the intersection at n visited scenes (d = 2, m = 9: the crossing filter's row,
    then the lane, speed, lateral speed and direction rows), the feasible ones: each scene is a
    reset advanced by 0-40 random-input steps, û a random input (the rows taken at it)."""
    sc = intersection.Scenario()

    def one(key):
        k_steps, k_len, k_u = jax.random.split(key, 3)
        s = intersection.reset(sc, key)
        length = jax.random.randint(k_len, (), 0, 40)

        def body(s, x):
            k, i = x
            nxt = intersection.step(sc, s, jax.random.uniform(k, (2,), minval=-1, maxval=2)).state
            return jax.tree.map(lambda a, b: jax.numpy.where(i < length, a, b), nxt, s), None

        s = jax.lax.scan(body, s, (jax.random.split(k_steps, 40), jax.numpy.arange(40)))[0]
        u_hat = jax.random.uniform(k_u, (2,), minval=-sc.tau_max, maxval=sc.tau_max)
        A, b = intersection.rows(sc, s, u_hat)
        return u_hat, A, b

    pool = 4 * n
    u_hat, A, b = (np.asarray(x) for x in jax.jit(jax.vmap(one))(jax.random.split(jax.random.key(seed), pool)))
    box = np.full((pool, 2), sc.tau_max)
    # feasible ones only, so that every reference solves the same problem
    keep = np.flatnonzero(np.asarray(cbfrl.project(u_hat, A, b, -box, box).feasible))[:n]
    if len(keep) < n:
        raise RuntimeError(f"only {len(keep)} of {pool} intersection scenes are feasible; need {n}")
    return Instances(u_hat[keep], A[keep], b[keep], -box[keep], box[keep], np.zeros(len(keep), int))


def ref_daqp(inst, idx):
    """DAQP's Model with update (its workspace reused) and the one-shot daqp.solve, each on inputs
    built before the clock starts; the faster of the two counts."""
    import daqp

    d, m = inst.u_hat.shape[1], inst.A.shape[1]
    fs = [np.ascontiguousarray(-inst.u_hat[i]) for i in idx]
    As = [np.ascontiguousarray(inst.A[i]) for i in idx]
    upper = [np.concatenate([inst.hi[i], inst.b[i]]) for i in idx]
    lower = [np.concatenate([inst.lo[i], np.full(m, -1e30)]) for i in idx]
    H = np.eye(d)
    model = daqp.Model()
    model.setup(H, fs[0], As[0], upper[0], lower[0])
    out = np.empty((len(idx), d))
    t = time.perf_counter()
    for k in range(len(idx)):
        model.update(f=fs[k], A=As[k], bupper=upper[k], blower=lower[k])
        out[k] = model.solve()[0]
    with_model = time.perf_counter() - t
    t = time.perf_counter()
    for k in range(len(idx)):
        daqp.solve(H, fs[k], As[k], upper[k], lower[k])
    return out, min(with_model, time.perf_counter() - t)


def ref_quadprog(inst, idx):
    import quadprog

    d = inst.u_hat.shape[1]
    eye = np.eye(d)
    # quadprog: min ½xᵀGx − aᵀx s.t. Cᵀx ≥ b
    Cs = [np.ascontiguousarray(np.vstack([-inst.A[i], -eye, eye]).T) for i in idx]
    rhs = [np.concatenate([-inst.b[i], -inst.hi[i], inst.lo[i]]) for i in idx]
    a = [np.ascontiguousarray(inst.u_hat[i]) for i in idx]
    out = np.empty((len(idx), d))
    t = time.perf_counter()
    for k in range(len(idx)):
        out[k] = quadprog.solve_qp(eye, a[k], Cs[k], rhs[k])[0]
    return out, time.perf_counter() - t


def ref_osqp(inst, idx):
    import osqp
    from scipy import sparse

    d, m = inst.u_hat.shape[1], inst.A.shape[1]
    full = lambda i: sparse.csc_matrix(np.vstack([inst.A[i] + 1e-300, np.eye(d)]))  # noqa: E731 (dense pattern)
    solver = osqp.OSQP()
    i0 = idx[0]
    lower = np.concatenate([np.full(m, -np.inf), inst.lo[i0]])
    solver.setup(
        sparse.eye(d, format="csc"),
        -inst.u_hat[i0],
        full(i0),
        lower,
        np.concatenate([inst.b[i0], inst.hi[i0]]),
        verbose=False,
    )
    qs = [-inst.u_hat[i] for i in idx]
    Axs = [full(i).data for i in idx]
    us = [np.concatenate([inst.b[i], inst.hi[i]]) for i in idx]
    out = np.empty((len(idx), d))
    t = time.perf_counter()
    for k in range(len(idx)):
        solver.update(q=qs[k], Ax=Axs[k], u=us[k])
        out[k] = solver.solve().x
    return out, time.perf_counter() - t


def ref_clarabel(inst, idx):
    import clarabel
    from scipy import sparse

    d, m = inst.u_hat.shape[1], inst.A.shape[1]
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    eye = np.eye(d)
    P = sparse.eye(d, format="csc")
    Gs = [sparse.csc_matrix(np.vstack([inst.A[i], eye, -eye])) for i in idx]
    hs = [np.concatenate([inst.b[i], inst.hi[i], -inst.lo[i]]) for i in idx]
    qs = [-inst.u_hat[i] for i in idx]
    cones = [clarabel.NonnegativeConeT(m + 2 * d)]
    out = np.empty((len(idx), d))
    t = time.perf_counter()
    for k in range(len(idx)):
        solver = clarabel.DefaultSolver(P, qs[k], Gs[k], hs[k], cones, settings)
        out[k] = solver.solve().x
    return out, time.perf_counter() - t


REFERENCES = {"daqp": ref_daqp, "quadprog": ref_quadprog, "osqp": ref_osqp, "clarabel": ref_clarabel}


def time_ours(args, repeats: int, solver: str = "auto") -> float:
    """Best of ``repeats`` calls (compilation done before); the result is fetched to the host."""
    np.asarray(cbfrl.project(*args, solver=solver).u)
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        np.asarray(cbfrl.project(*args, solver=solver).u)
        best = min(best, time.perf_counter() - t)
    return best


class _NullEnv(gym.Env):
    """An env whose step costs nothing: what a filter adds to it is the filter's own cost."""

    def __init__(self, d: int):
        self.action_space = gym.spaces.Box(-1.0, 1.0, (d,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)
        self._obs = np.zeros(1)

    def reset(self, *, seed=None, options=None):
        return self._obs, {}

    def step(self, action):
        return self._obs, 0.0, False, False, {}


def single_problem(families, rounds: int = 30, calls: int = 300) -> None:
    """cbfrl.project on one numpy problem and SafetyFilter's overhead per step, against daqp.solve."""
    import daqp

    print("\none problem from numpy (µs a call, best of rounds): cbfrl.project against daqp.solve,")
    print("and SafetyFilter's step minus the bare env step (rows that cost nothing)")
    print(f"{'(d, m)':>8} {'project':>8} {'daqp':>8} {'ratio':>6} {'filter':>8} {'ratio':>6}")
    rng = np.random.default_rng(1)
    for d, m in families:
        inst = generate(rng, 64, d, m, kinds=("random",))
        feasible = np.flatnonzero(np.asarray(cbfrl.project(*inst[:5]).feasible))
        i = int(feasible[0])
        u_hat, A, b, lo, hi = (np.ascontiguousarray(x[i]) for x in inst[:5])
        H, f = np.eye(d), -u_hat
        upper, lower = np.concatenate([hi, b]), np.concatenate([lo, np.full(m, -1e30)])
        action = u_hat.astype(np.float32)
        bare = _NullEnv(d)
        filtered = SafetyFilter(_NullEnv(d), rows=lambda x, u, A=A, b=b: (A, b))
        bare.reset()
        filtered.reset()
        ref = daqp.solve(H, f, A, upper, lower)[0]
        err = float(np.abs(cbfrl.project(u_hat, A, b, lo, hi).u - ref).max())
        if err > 1e-9:
            raise RuntimeError(f"({d}, {m}): cbfrl.project differs from DAQP by {err}")
        work = {
            "project": partial(cbfrl.project, u_hat, A, b, lo, hi),
            "daqp": partial(daqp.solve, H, f, A, upper, lower),
            "filtered": partial(filtered.step, action),
            "bare": partial(bare.step, action),
        }
        best = dict.fromkeys(work, np.inf)
        for _ in range(rounds):
            for name, call in work.items():
                t = time.perf_counter()
                for _ in range(calls):
                    call()
                best[name] = min(best[name], (time.perf_counter() - t) / calls)
        overhead = best["filtered"] - best["bare"]
        print(
            f"{f'({d}, {m})':>8} {best['project'] * 1e6:>8.2f} {best['daqp'] * 1e6:>8.2f}"
            f" {best['project'] / best['daqp']:>5.2f}x {overhead * 1e6:>8.2f} {overhead / best['daqp']:>5.2f}x",
            flush=True,
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 4096, 65536])
    parser.add_argument("--ref-problems", type=int, default=2000, help="problems each reference solves per cell")
    parser.add_argument(
        "--families",
        type=str,
        nargs="+",
        default=[*(f"{d},{m}" for d, m in FAMILIES), "intersection"],
        help="d,m of random instances, or 'intersection' (QP 43 at visited scenes of the case study)",
    )
    parser.add_argument("--single-only", action="store_true", help="only the one-problem table (project, filter)")
    args = parser.parse_args()
    single = [(2, 4), (6, 8), (8, 20)]
    if args.single_only:
        single_problem(single)
        return
    rng = np.random.default_rng(0)
    kernel = "the C++ kernel" if _native.available() else "the JAX solver (no kernel)"
    print(f"ours: cbfrl.project, the general case by {kernel}; 'jax µs': the same call on the JAX solver")
    header = f"{'(d, m)':>8} {'batch':>6} {'ours µs':>9} {'on-device':>9} {'jax µs':>9} {'ours /s':>10}"
    header += "".join(f" {name + ' µs':>12}" for name in REFERENCES)
    header += f" {'speed-up':>9} {'on-device':>9} {'jax':>7} {'max err':>9}"
    print(header)
    rows = []
    for fam in args.families:
        d, m = (2, intersection.Scenario().rows) if fam == "intersection" else map(int, fam.split(","))
        for batch in args.batches:
            if fam == "intersection":
                inst = intersection_instances(batch)
            else:
                inst = generate(rng, batch, d, m, kinds=("random",))
            repeats = 200 if batch == 1 else (20 if batch <= 4096 else 5)
            host_args = (inst.u_hat, inst.A, inst.b, inst.lo, inst.hi)
            if batch == 1:  # one problem as a user passes it, (d,), (m, d), (m,): the host path
                host_args = tuple(x[0] for x in host_args)
            ours = time_ours(host_args, repeats) / batch
            # the same batch already in device arrays, as inside a training loop (no host checks)
            ours_dev = time_ours(tuple(jax.device_put(x) for x in host_args), repeats) / batch
            # the pure-JAX solver of the same method (the path off CPU, and without a compiler)
            ours_jax = time_ours(host_args, repeats, solver="jax") / batch
            u_jax = np.asarray(cbfrl.project(*host_args, solver="jax").u).reshape(batch, d)
            u = np.asarray(cbfrl.project(*host_args).u).reshape(batch, d)
            idx = np.arange(min(batch, args.ref_problems))
            idx = np.resize(idx, max(len(idx), 200))  # small batches: time 200 calls
            per = {}
            ref_u = None
            for name, fn in REFERENCES.items():
                x, seconds = fn(inst, idx)
                per[name] = seconds / len(idx)
                if name == "daqp":
                    ref_u = x
            fastest = min(per.values())
            err = float(max(np.abs(u[idx] - ref_u).max(), np.abs(u_jax[idx] - ref_u).max()))
            label = "intersect" if fam == "intersection" else f"({d}, {m})"
            line = f"{label:>8} {batch:>6} {ours * 1e6:>9.3f} {ours_dev * 1e6:>9.3f} {ours_jax * 1e6:>9.3f}"
            line += f" {1 / ours:>10.3g}"
            line += "".join(f" {per[name] * 1e6:>12.2f}" for name in REFERENCES)
            line += f" {fastest / ours:>8.1f}x {fastest / ours_dev:>8.1f}x {fastest / ours_jax:>6.1f}x {err:>9.1e}"
            print(line, flush=True)
            rows.append((d, m, batch, ours, per, err))
    # how the cost grows: per-problem time at the largest batch against rows and dims
    big = max(args.batches)
    print(
        f"\ncost per problem at batch {big} (µs): "
        + ", ".join(f"({d},{m}) {t * 1e6:.2f}" for d, m, b, t, _, _ in rows if b == big)
    )
    single_problem(single)


if __name__ == "__main__":
    main()
