"""Why Projected-PO and Guided-PO stop at the intersection: the measurements behind the README.

    python examples/intersection_diagnostics.py [--instances 5] [--episodes 300]

1. The rows at zero input, on the states an ego coasting through the scene visits: how often a
   row is broken, which one, how far u = 0 is from its half-space (m/s²), and where the
   minimum-norm correction points.
2. The same coasting ego through QP (43): how many episodes meet an infeasible QP, and where.
3. Projected-PO as Table 4 trains it, with the policy-space projection and without it (rows that
   never bind, so only the reward step of eq (7) moves the policy): the NER through training and
   the indices on Table 4's 100 test cases.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from cbfrl import project
from cbfrl.algos import ppo
from cbfrl.envs import intersection as I
from cbfrl.experiments import table4


def coasting(sc: I.Scenario, key, filtered: bool):
    """One episode at zero input (through QP (43) when ``filtered``), per step: alive, rows,
    infeasible, the smallest h, the ego's x and the nearest distance."""
    lo, hi = jnp.full(2, -sc.tau_max), jnp.full(2, sc.tau_max)

    def body(c, _):
        s, alive = c
        A, b = I.rows(sc, s)
        u, feasible = jnp.zeros(2), jnp.array(True)
        if filtered:
            res = project(u, A, b - 1e-4, lo, hi)
            u, feasible = res.u, res.feasible
        out = I.step(sc, s, u)
        rec = (alive, A, b, alive & ~feasible, jnp.min(I.barrier(sc, s)), s.p[0, 0], jnp.min(I.distances(s)))
        kept = jax.tree.map(lambda x, y: jnp.where(alive, x, y), out.state, s)
        return (kept, alive & ~(out.terminated | out.violated)), rec

    return jax.lax.scan(body, (I.reset(sc, key), jnp.array(True)), None, sc.horizon)[1]


def rows_at_zero_input(sc: I.Scenario, keys) -> dict:
    """Statistics of the rows at u = 0 on the states a coasting ego visits."""
    alive, A, b, *_ = jax.jit(jax.vmap(lambda k: coasting(sc, k, False)))(keys)
    keep = np.asarray(alive)
    A, b = np.asarray(A)[keep], np.asarray(b)[keep]
    norm = np.linalg.norm(A, axis=-1)
    dist = b / norm  # u = 0's signed distance to each half-space (no row here is without u)
    broken = dist.min(axis=1) < 0
    worst = dist.argmin(axis=1)[broken]
    names = [f"vehicle {i + 1}" for i in range(sc.n_others)] + ["lane +", "lane −", "v ≤ v_max", "v ≥ 0"]
    rows = np.arange(len(A))[broken]
    direction = -A[rows, worst] / norm[rows, worst][:, None]  # the minimum-norm correction
    return {
        "states": len(b),
        "broken_share": float(broken.mean()),
        "worst_row": {n: int(np.sum(worst == j)) for j, n in enumerate(names)},
        "outside_median": float(-np.median(dist.min(axis=1)[broken])),
        "row_norm_median": np.median(norm, axis=0).tolist(),
        "backwards_share": float(np.mean(direction[:, 0] < 0)),
        "mean_abs_direction": np.abs(direction).mean(axis=0).tolist(),
    }


def filtered_coasting(sc: I.Scenario, keys) -> dict:
    """Where a coasting ego, filtered by QP (43), first meets an infeasible QP."""
    _, _, _, infeasible, h, x, d = jax.jit(jax.vmap(lambda k: coasting(sc, k, True)))(keys)
    infeasible = np.asarray(infeasible)
    hit = np.flatnonzero(infeasible.any(axis=1))
    first = infeasible[hit].argmax(axis=1)
    at_first = {name: np.asarray(a)[hit, first] for name, a in (("h", h), ("x", x), ("distance", d))}
    return {"episodes": len(keys), "with_infeasible": len(hit), "at_first": at_first}


def report(rows: dict, coast: dict) -> None:
    print(f"1. {rows['states']} visited states; {100 * rows['broken_share']:.1f} % break a row at u = 0")
    print("   worst row:", rows["worst_row"])
    print(f"   u = 0 lies outside the worst row's half-space by {rows['outside_median']:.2f} m/s² (median)")
    print("   median |A_j| per row: " + ", ".join(f"{x:.3f}" for x in rows["row_norm_median"]))
    x_, y_ = rows["mean_abs_direction"]
    back = 100 * rows["backwards_share"]
    print(f"   its correction: backwards in {back:.0f} %, mean |x̂| {x_:.2f}, mean |ŷ| {y_:.2f}")
    hit, n = coast["with_infeasible"], coast["episodes"]
    print(f"2. coasting through QP (43): {hit} of {n} episodes meet an infeasible QP")
    for name, v in coast["at_first"].items():
        if len(v):
            lo, hi = np.percentile(v, [10, 90])
            print(f"   at the first one, {name}: median {np.median(v):.2f}, 10-90 % {lo:.2f} to {hi:.2f}")


def never_binding(task, n_rows: int):
    """The task with rows that no input can break: Projected-PO's projection has nothing to do."""
    return task._replace(rows=lambda s, u: (jnp.zeros((n_rows, task.act_dim)), jnp.ones(n_rows)))


def projection_ablation(instances: int) -> None:
    cfg = table4.Table4(instances=instances)
    config = cfg.config("projected")
    keys = jax.random.split(jax.random.key(cfg.seed), instances)
    cases = table4.case_keys(cfg)
    print(f"3. Projected-PO, {instances} instances × {config.iterations} iterations (Table 4's settings):")
    base = I.task(table4.TRAIN)
    for name, task in (("with the projection", base), ("without it", never_binding(base, table4.TRAIN.rows))):
        t = time.perf_counter()
        learners, blocks = jax.device_get(jax.jit(jax.vmap(lambda k, task=task: ppo.train(config, task, k)))(keys))
        r = table4.summarize(table4.test_instances(config, learners, cases))
        ner = np.asarray(blocks.ner).mean(axis=0)
        tenths = " ".join(f"{x.mean():.2f}" for x in np.array_split(ner, 10))
        print(f"   {name}: NER by tenth of training {tenths}")
        print(
            f"     test cases: success {r['success']:.1f} %, collisions {r['collision']:.1f} %"
            f" ({time.perf_counter() - t:.0f} s)"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--instances", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=300)
    args = parser.parse_args()
    if args.instances < 1 or args.episodes < 1:
        parser.error("--instances and --episodes must be ≥ 1")
    sc = I.Scenario()
    keys = jax.random.split(jax.random.key(1), args.episodes)
    report(rows_at_zero_input(sc, keys), filtered_coasting(sc, keys))
    projection_ablation(args.instances)


if __name__ == "__main__":
    main()
