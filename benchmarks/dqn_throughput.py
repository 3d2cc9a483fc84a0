"""Our Vanilla-DQN against Stable-Baselines3's DQN on CartPole-v1, same hyperparameters, one run each.

    pip install -e '.[sb3]'   # torch (use the CPU build: pip install torch==2.13.0 on this machine)
    python benchmarks/dqn_throughput.py [--steps 50000] [--seed 0] [--rounds 2]

Both train one agent for ``--steps`` environment steps with the same settings (network 64-64 ReLU,
Adam, Huber loss, gradient clipping 10, replay buffer, batch, γ, ε schedule, train frequency, one
gradient step per update, hard target copies at the same interval). The task is plain CartPole-v1
for both: no barrier, episodes end as Gymnasium's do. Reported: environment steps per second
(wall clock; ours including tracing and JIT compilation, timed after the JAX runtime has started,
as SB3 is timed after torch is imported; SB3 with torch on 1 thread, as advised on 2
cores) and the mean return of 10 greedy evaluation episodes at the end. Ours runs twice per
round on a persistent compilation cache that starts empty: cold (it compiles and writes the
cache) and warm (the next process's case: the program read from the cache, as every ``cbfrl``
command does by default); each ratio is taken against SB3's run of the same round.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import isolated
from cbfrl.algos import dqn
from cbfrl.algos.dqn import learner
from cbfrl.envs import control


def ours(cfg: dqn.Config, seed: int) -> tuple[float, float, float]:
    """(env steps/s including compilation, final return, seconds of tracing and compilation)."""
    task = control.discrete(control.cart_pole().without_barrier())  # Gymnasium's CartPole-v1 as it is
    jax.block_until_ready(jax.numpy.zeros(1) + 1)  # start the runtime (as importing torch does for SB3)
    keys = jax.random.split(jax.random.key(seed), 1)
    t = time.perf_counter()
    compiled = learner.train_seeds.lower(cfg, task, keys).compile()
    compile_s = time.perf_counter() - t
    result = compiled(keys)
    jax.block_until_ready(result)
    seconds = time.perf_counter() - t
    return cfg.total_steps / seconds, float(result.metrics.eval.ret[0, -1]), compile_s


def sb3(cfg: dqn.Config, seed: int) -> tuple[float, float, float]:
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.evaluation import evaluate_policy

    torch.set_num_threads(1)
    env = gym.make("CartPole-v1")
    model = DQN(
        "MlpPolicy",
        env,
        learning_rate=cfg.lr,
        buffer_size=cfg.buffer_size,
        learning_starts=cfg.learning_starts,
        batch_size=cfg.batch_size,
        gamma=cfg.gamma,
        train_freq=cfg.train_freq,
        gradient_steps=cfg.gradient_steps,
        target_update_interval=cfg.target_update,
        exploration_fraction=cfg.exploration_fraction,
        exploration_initial_eps=cfg.eps_start,
        exploration_final_eps=cfg.eps_end,
        max_grad_norm=cfg.max_grad_norm,
        policy_kwargs={"net_arch": list(cfg.hidden)},
        seed=seed,
        device="cpu",
        verbose=0,
    )
    t = time.perf_counter()
    model.learn(total_timesteps=cfg.total_steps)
    seconds = time.perf_counter() - t
    mean_return, _ = evaluate_policy(model, gym.make("CartPole-v1"), n_eval_episodes=10, deterministic=True)
    return cfg.total_steps / seconds, float(mean_return), 0.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=50_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rounds", type=int, default=2, help="rounds of (cold, warm, SB3)")
    parser.add_argument("--ours-only", action="store_true", help=argparse.SUPPRESS)  # (a cold or warm run)
    args = parser.parse_args()
    if args.steps < 1 or args.rounds < 1:
        parser.error("--steps and --rounds must be positive")
    cfg = dqn.Config(variant="vanilla", total_steps=args.steps, eval_every=args.steps)
    if args.ours_only:
        isolated.enable_in_child()
        print(json.dumps(ours(cfg, args.seed)))
        return
    print(f"CartPole-v1, {args.steps} steps, seed {args.seed}, settings: {cfg}")
    print(f"{'':42s} {'env steps/s':>12s} {'final return':>13s} {'compile s':>10s} {'vs SB3':>7s}")
    for r in range(args.rounds):
        # each of ours in a process of its own, on a cache that starts empty in every round
        folder, flags = isolated.fresh_cache(), ["--ours-only", "--steps", str(args.steps), "--seed", str(args.seed)]
        cold, warm = (isolated.run(__file__, flags, folder) for _ in range(2))
        theirs = sb3(cfg, args.seed)
        for name, (rate, ret, comp) in (("cbfrl, cold cache", cold), ("cbfrl, warm cache", warm)):
            print(f"{name + f' (round {r + 1})':42s} {rate:12.0f} {ret:13.1f} {comp:10.2f} {rate / theirs[0]:6.1f}x")
        print(f"{f'Stable-Baselines3 DQN, 1 thread (round {r + 1})':42s} {theirs[0]:12.0f} {theirs[1]:13.1f}")
        run_only = args.steps / (args.steps / cold[0] - cold[2])
        print(f"{'':42s} compiled run alone: {run_only:.0f} env steps/s, {run_only / theirs[0]:.1f}x SB3")


if __name__ == "__main__":
    main()
