"""Is QP (43) a valid safety filter at the intersection? The measurement behind docs/reproduction.md.

    python examples/intersection_diagnostics.py [--scenes 1000] [--filter crossing|eq39]

Every scene (the same ``--scenes`` initial scenes for every driver, a third each without noise,
with observation noise and with behaviour noise, as Table 4's test cases) is driven to its end
by a proposer whose every input passes through QP (43) (:func:`cbfrl.project` on
:func:`cbfrl.envs.intersection.rows` at the proposal):

* ``zero``: coasting, the input u = 0;
* ``random``: a uniform input in the box, drawn anew every second (10 steps) and held;
* ``rule``: the hand-made :func:`~cbfrl.envs.intersection.crossing_rule` driver;

and, for comparison, ``rule`` without the filter. Printed per driver: the share of episodes
with a collision, with an infeasible QP, and successful, and whether every collision happened
on a step whose QP was infeasible (a filter that is feasible must not let the ego collide).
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
            res = project(u, A, b - 1e-4, lo, hi)  # the margin ppo.Config.shield_margin uses
            u, feasible = res.u, res.feasible
        out = I.step(sc, s, u)
        kept = jax.tree.map(lambda x, y: jnp.where(alive, x, y), out.state, s)
        rec = (alive & out.violated, alive & ~feasible, alive & out.terminated, alive)
        return (kept, alive & ~(out.violated | out.terminated), held), rec

    init = (I.reset(sc, key), jnp.array(True), jnp.zeros(2))
    return jax.lax.scan(body, init, jax.random.split(jax.random.fold_in(key, 1), sc.horizon))[1]


def measure(scenes: int, proposer: str, filtered: bool = True, filter_: str = "crossing", seed: int = 0) -> dict:
    """The filter's measurement for one driver over ``scenes`` scenes (shares in %)."""
    if scenes < len(NOISE):
        raise ValueError(f"scenes must be ≥ {len(NOISE)}, got {scenes}")
    if proposer not in PROPOSERS:
        raise ValueError(f"proposer must be one of {PROPOSERS}, got {proposer!r}")
    keys = jax.random.split(jax.random.key(seed), scenes)
    parts = []
    for i, base in enumerate(NOISE):
        sc = I.Scenario(**{**base.__dict__, "filter": filter_})
        run = jax.jit(jax.vmap(lambda k, sc=sc: episode(sc, k, proposer, filtered)))
        parts.append(jax.device_get(run(keys[i :: len(NOISE)])))
    collision, infeasible, success, alive = (np.concatenate([p[j] for p in parts]) for j in range(4))
    collided, unsolvable = collision.any(axis=1), infeasible.any(axis=1)
    return {
        "episodes": scenes,
        "steps": int(alive.sum()),
        "collision": 100 * float(collided.mean()),
        "infeasible_episodes": 100 * float(unsolvable.mean()),
        "infeasible_steps": int(infeasible.sum()),
        "success": 100 * float(success.any(axis=1).mean()),
        "collisions_on_feasible_steps": int(np.sum(collision & ~infeasible)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=1000)
    parser.add_argument("--filter", choices=("crossing", "eq39"), default="crossing")
    args = parser.parse_args()
    if args.scenes < len(NOISE):
        parser.error(f"--scenes must be ≥ {len(NOISE)}")
    print(f"QP (43) with the {args.filter!r} vehicle rows, {args.scenes} scenes:")
    print(f"{'driver':24s} {'collisions':>11s} {'infeasible ep.':>15s} {'success':>8s}  collisions on feasible steps")
    runs = [(p, True) for p in PROPOSERS] + [("rule", False)]
    for proposer, filtered in runs:
        t = time.perf_counter()
        r = measure(args.scenes, proposer, filtered, args.filter)
        name = f"{proposer} + QP (43)" if filtered else f"{proposer} alone"
        print(
            f"{name:24s} {r['collision']:10.1f}% {r['infeasible_episodes']:14.1f}% {r['success']:7.1f}%"
            f"  {r['collisions_on_feasible_steps']}  ({r['steps']} steps, {time.perf_counter() - t:.0f} s)"
        )


if __name__ == "__main__":
    main()
