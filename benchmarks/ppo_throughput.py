"""Our Penalized-PO and Projected-PO (with the shield) against Stable-Baselines3's PPO on Hopper-v5
(``--env`` another task of Table 3), matched settings; with ``--baselines``, our PPO-Lagrangian,
CPO and PCPO too.

    pip install -e '.[sb3]'   # torch (use the CPU build: pip install torch==2.13.0 on this machine)
    python benchmarks/ppo_throughput.py [--env Hopper-v5] [--steps 204800] [--seed 0] [--rounds 1] [--baselines]

Every run collects 2048 transitions per update from 8 environments × 256 steps and takes 10 epochs
of minibatches of 64 on a 64-64 policy and a 64-64 value network (SB3: ``DummyVecEnv`` of 8
envs of the task; its 1-env layout, 2048 steps from one env, is also timed). SB3's PPO has no safety
at all; ours run the velocity spec of ``cbfrl.envs.locomotion`` (Projected-PO with its rows at
every step: finite differences of the engine's step over the input, and a batched CBF
projection). Reported: environment steps per second, wall clock from the start of training to its
end (ours including tracing and compilation, and one deterministic evaluation episode at the end;
SB3 with torch on 1 thread), and the training episodes' mean return and cost per 1000 steps. The
runs repeat in ``--rounds`` interleaved rounds, and each ratio is taken within a round. Each of
ours runs twice per round, each time in a process of its own on a compilation cache that starts
empty in the round: cold (it compiles and fills the cache) and warm (the programs read back, as
the next ``cbfrl`` command of the same settings reads them). The default budget is Hopper's in
``cbfrl reproduce table3`` (204,800 steps; a round of the default runs takes about 12 minutes
here)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import isolated
from cbfrl.algos import po
from cbfrl.algos.po import host_driver
from cbfrl.envs import locomotion


def ours(cfg: po.Config, spec: locomotion.Spec, seed: int) -> tuple[float, float, float]:
    """(env steps/s, mean training-episode return, cost per 1000 steps)."""
    jax.block_until_ready(jax.numpy.zeros(1) + 1)  # start the runtime (as importing torch does for SB3)
    t = time.perf_counter()
    _, blocks = host_driver.train(cfg, spec, jax.random.key(seed))
    seconds = time.perf_counter() - t
    s = host_driver.stack(blocks).safety
    steps = cfg.iterations * cfg.batch
    return steps / seconds, float(s.return_sum.sum() / max(s.episodes.sum(), 1)), 1000 * float(s.cost.sum()) / steps


def sb3(cfg: po.Config, spec: locomotion.Spec, seed: int, n_envs: int) -> tuple[float, float, float]:
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv

    torch.set_num_threads(1)

    class Tally(BaseCallback):
        """Training episodes' returns, and the steps over the velocity limit (the same spec)."""

        def __init__(self):
            super().__init__()
            self.returns, self.cost = [], 0

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                speed = math.hypot(info["x_velocity"], info["y_velocity"]) if spec.planar else info["x_velocity"]
                self.cost += speed > spec.v_max
                if "episode" in info:
                    self.returns.append(info["episode"]["r"])
            return True

    from stable_baselines3.common.monitor import Monitor

    env = DummyVecEnv([lambda: Monitor(gym.make(spec.env_id)) for _ in range(n_envs)])
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=cfg.batch // n_envs,
        batch_size=cfg.batch // cfg.minibatches,
        n_epochs=cfg.epochs,
        learning_rate=cfg.lr,
        gamma=cfg.gamma,
        gae_lambda=cfg.gae_lambda,
        max_grad_norm=cfg.max_grad_norm,
        policy_kwargs={"net_arch": {"pi": list(cfg.hidden), "vf": list(cfg.hidden)}},
        seed=seed,
        device="cpu",
        verbose=0,
    )
    tally = Tally()
    steps = cfg.iterations * cfg.batch
    t = time.perf_counter()
    model.learn(total_timesteps=steps, callback=tally)
    seconds = time.perf_counter() - t
    return steps / seconds, float(np.mean(tally.returns)) if tally.returns else float("nan"), 1000 * tally.cost / steps


OURS = {
    "penalized": ("cbfrl Penalized-PO (no shield)", {"variant": "penalized"}),
    "projected-shield": ("cbfrl Projected-PO + shield", {"variant": "projected", "shield": True}),
    "lagrangian": ("cbfrl PPO-Lagrangian", {"variant": "lagrangian"}),
    "cpo": ("cbfrl CPO", {"variant": "cpo"}),
    "pcpo": ("cbfrl PCPO", {"variant": "pcpo"}),
}
"""Our runs: the name a ``--ours-only`` process is given, its label and its config."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=204_800)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--env", choices=list(locomotion.SPECS), default="Hopper-v5", help="the task")
    parser.add_argument("--rounds", type=int, default=1, help="interleaved rounds of all the runs")
    parser.add_argument("--baselines", action="store_true", help="also time PPO-Lagrangian, CPO and PCPO")
    parser.add_argument("--ours-only", choices=list(OURS), help=argparse.SUPPRESS)  # (one cold or warm run)
    args = parser.parse_args()
    if args.steps < 1 or args.rounds < 1:
        parser.error("--steps and --rounds must be positive")
    base = po.Config(n_envs=8, n_steps=256, minibatches=32, epochs=10, eval_episodes=1)
    iterations = max(1, args.steps // base.batch)
    base = replace(base, iterations=iterations, eval_every=iterations)
    spec = locomotion.SPECS[args.env]
    if args.ours_only:
        isolated.enable_in_child()
        print(json.dumps(ours(replace(base, **OURS[args.ours_only][1]), spec, args.seed)))
        return
    names = list(OURS) if args.baselines else ["penalized", "projected-shield"]
    flags = ["--steps", str(args.steps), "--seed", str(args.seed), "--env", args.env]
    layouts = {"Stable-Baselines3 PPO, 8 envs (no safety)": 8, "Stable-Baselines3 PPO, 1 env (no safety)": 1}
    # this machine's speed drifts by tens of percent over minutes: the runs alternate, and each
    # round's ratios are taken between runs made minutes apart, never across rounds
    rounds = []
    for _ in range(args.rounds):
        folder, r = isolated.fresh_cache(), {}  # a cache that starts empty in every round
        for name in names:
            label = OURS[name][0]
            for state in ("cold", "warm"):  # the first process fills the cache, the second reads it
                r[f"{label}, {state} cache"] = tuple(isolated.run(__file__, [*flags, "--ours-only", name], folder))
        for label, n_envs in layouts.items():
            r[label] = sb3(base, spec, args.seed, n_envs)
        rounds.append(r)
    print(f"{args.env}, {iterations * base.batch} steps, seed {args.seed}, velocity limit {spec.v_max} m/s")
    print(f"{'':50s} {'env steps/s (each round)':>26s} {'train return':>13s} {'cost/1000':>10s}")
    for label in rounds[0]:
        rates = " ".join(f"{r[label][0]:6.0f}" for r in rounds)
        _, ret, cost = rounds[0][label]
        print(f"{label:50s} {rates:>26s} {ret:13.1f} {cost:10.1f}")
    for label in (x for x in rounds[0] if x not in layouts):
        ratios = [r[label][0] / max(r[x][0] for x in layouts) for r in rounds]
        per_round = " ".join(f"{x:.2f}x" for x in ratios)
        print(f"{label} / SB3 (faster layout), per round: {per_round}; median {np.median(ratios):.2f}x")


if __name__ == "__main__":
    main()
