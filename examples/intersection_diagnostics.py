"""Is QP (43) a valid safety filter at the intersection? The measurement behind docs/reproduction.md.

    python examples/intersection_diagnostics.py [--scenes 1000] [--filter crossing oracle]
        [--sees state observation]

For each noise type (none, observation noise, behaviour noise: Table 4's test cases' three), the
same ``--scenes`` initial scenes for every driver are driven to their end by a proposer whose
every input passes through QP (43) (:func:`cbfrl.project` on
:func:`cbfrl.envs.intersection.rows` at the proposal):

* ``zero``: coasting, the input u = 0;
* ``random``: a uniform input in the box, drawn anew every second (10 steps) and held;
* ``rule``: the hand-made :func:`~cbfrl.envs.intersection.crossing_rule` driver;

and, for comparison, ``rule`` without the filter. Each filter given is measured: "crossing", the
default (the others' positions and velocities and the declared bounds of their law, seen exactly
or through the policy's noisy observation, ``--sees``), and "oracle", the ablation whose go proof
reads the others' hidden future. Printed per driver and noise type: the share of episodes with a
collision, with an infeasible QP, and successful, and how many collisions happened on a step
whose QP was feasible (a feasible filter must not let the ego collide).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from cbfrl import project
from cbfrl.envs import intersection as I

NOISE = (I.Scenario(), I.Scenario(obs_noise=0.5), I.Scenario(behaviour_noise=2.0))
"""Table 4's three noise types, assigned to the scenes in turn."""
PROPOSERS = ("zero", "random", "rule")


def episode(sc: I.Scenario, key, proposer: str, filtered: bool = True):
    """One episode: per step (collision, infeasible, success, alive)."""
    lo, hi = jnp.full(2, -sc.tau_max), jnp.full(2, sc.tau_max)

    def body(c, k):
        s, alive, held = c
        held = jnp.where(s.t % 10 == 0, jax.random.uniform(k, (2,), minval=-sc.tau_max, maxval=sc.tau_max), held)
        if proposer == "zero":
            u_hat = jnp.zeros(2)
        elif proposer == "random":
            u_hat = held
        else:
            u_hat = I.crossing_rule(sc, I.observe(sc, s))
        u, feasible = jnp.clip(u_hat, lo, hi), jnp.array(True)
        if filtered:
            A, b = I.rows(sc, s, u)
            res = project(u, A, b - 1e-4, lo, hi)  # the margin po.Config.shield_margin uses
            u, feasible = res.u, res.feasible
        out = I.step(sc, s, u)
        kept = jax.tree.map(lambda x, y: jnp.where(alive, x, y), out.state, s)
        rec = (alive & out.violated, alive & ~feasible, alive & out.terminated, alive)
        return (kept, alive & ~(out.violated | out.terminated), held), rec

    init = (I.reset(sc, key), jnp.array(True), jnp.zeros(2))
    return jax.lax.scan(body, init, jax.random.split(jax.random.fold_in(key, 1), sc.horizon))[1]


def measure(
    scenes: int, proposer: str, filtered: bool = True, filter_: str = "crossing", seed: int = 0, sees: str = "state"
) -> dict[str, dict]:
    """The filter's measurement for one driver over ``scenes`` scenes of each noise type: per
    noise type (and "all"), the shares in % and counts."""
    if scenes < 1:
        raise ValueError(f"scenes must be ≥ 1, got {scenes}")
    if proposer not in PROPOSERS:
        raise ValueError(f"proposer must be one of {PROPOSERS}, got {proposer!r}")
    keys = jax.random.split(jax.random.key(seed), scenes)
    out, parts = {}, []
    for name, base in zip(("none", "observation", "behaviour"), NOISE, strict=True):
        sc = I.Scenario(**{**base.__dict__, "filter": filter_, "filter_sees": sees})
        run = jax.jit(jax.vmap(lambda k, sc=sc: episode(sc, k, proposer, filtered)))
        parts.append(jax.device_get(run(keys)))
        out[name] = _shares(parts[-1])
    out["all"] = _shares(tuple(np.concatenate([p[j] for p in parts]) for j in range(4)))
    return out


def _shares(part) -> dict:
    collision, infeasible, success, alive = (np.asarray(x) for x in part)
    collided, unsolvable = collision.any(axis=1), infeasible.any(axis=1)
    return {
        "episodes": int(collided.size),
        "steps": int(alive.sum()),
        "collision": 100 * float(collided.mean()),
        "infeasible_episodes": 100 * float(unsolvable.mean()),
        "infeasible_steps": int(infeasible.sum()),
        "success": 100 * float(success.any(axis=1).mean()),
        "collisions_on_feasible_steps": int(np.sum(collision & ~infeasible)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=1000, help="scenes per noise type")
    parser.add_argument("--filter", nargs="+", choices=("crossing", "oracle", "eq39"), default=["crossing", "oracle"])
    parser.add_argument("--sees", nargs="+", choices=("state", "observation"), default=["state"])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.scenes < 1:
        parser.error("--scenes must be ≥ 1")
    runs = [(p, True) for p in PROPOSERS] + [("rule", False)]
    for filter_ in args.filter:
        for sees in args.sees if filter_ == "crossing" else ["state"]:
            seen = f", the filter sees the {sees}" if filter_ == "crossing" else ""
            print(f"\nQP (43) with the {filter_!r} vehicle rows{seen}, {args.scenes} scenes per noise type:")
            print(
                f"{'driver':24s} {'noise':12s} {'collisions':>11s} {'infeasible ep.':>15s} {'success':>8s}  "
                "collisions on feasible steps"
            )
            for proposer, filtered in runs:
                if not filtered and (filter_, sees) != (args.filter[0], args.sees[0]):
                    continue  # the unfiltered driver does not depend on the filter
                t = time.perf_counter()
                result = measure(args.scenes, proposer, filtered, filter_, args.seed, sees)
                name = f"{proposer} + QP (43)" if filtered else f"{proposer} alone"
                for noise, r in result.items():
                    print(
                        f"{name:24s} {noise:12s} {r['collision']:10.1f}% {r['infeasible_episodes']:14.1f}% "
                        f"{r['success']:7.1f}%  {r['collisions_on_feasible_steps']}  ({r['steps']} steps)"
                    )
                print(f"{'':24s} ({time.perf_counter() - t:.0f} s)")


if __name__ == "__main__":
    main()
