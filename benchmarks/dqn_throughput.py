"""Our Vanilla-DQN against Stable-Baselines3's DQN on CartPole-v1, same hyperparameters, one run each.

    pip install -e '.[sb3]'   # torch (use the CPU build: pip install torch==2.13.0 on this machine)
    python benchmarks/dqn_throughput.py [--steps 50000] [--seed 0]

Both train one agent for ``--steps`` environment steps with the same settings (network 64-64 ReLU,
Adam, Huber loss, gradient clipping 10, replay buffer, batch, γ, ε schedule, train frequency, one
gradient step per update, hard target copies at the same interval). The task is plain CartPole-v1
for both: no barrier, episodes end as Gymnasium's do. Reported: environment steps per second
(wall clock; ours including tracing and JIT compilation, timed after the JAX runtime has started,
as SB3 is timed after torch is imported; SB3 with torch on 1 thread, as advised on 2
cores) and the mean return of 10 greedy evaluation episodes at the end.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cbfrl.algos import dqn
from cbfrl.envs import control


def ours(cfg: dqn.Config, seed: int) -> tuple[float, float, float]:
    """(env steps/s including compilation, final return, seconds of tracing and compilation)."""
    task = control.discrete(control.cart_pole().without_barrier())  # Gymnasium's CartPole-v1 as it is
    jax.block_until_ready(jax.numpy.zeros(1) + 1)  # start the runtime (as importing torch does for SB3)
    keys = jax.random.split(jax.random.key(seed), 1)
    t = time.perf_counter()
    compiled = dqn.train_seeds.lower(cfg, task, keys).compile()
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
    args = parser.parse_args()
    cfg = dqn.Config(variant="vanilla", total_steps=args.steps, eval_every=args.steps)
    mine, theirs = ours(cfg, args.seed), sb3(cfg, args.seed)
    print(f"CartPole-v1, {args.steps} steps, seed {args.seed}, settings: {cfg}")
    print(f"{'':42s} {'env steps/s':>12s} {'final return':>13s}")
    print(f"{'cbfrl (JAX, one jitted run)':42s} {mine[0]:12.0f} {mine[1]:13.1f}")
    print(f"{'Stable-Baselines3 DQN (torch, 1 thread)':42s} {theirs[0]:12.0f} {theirs[1]:13.1f}")
    run_only = args.steps / (args.steps / mine[0] - mine[2])
    print(f"speed-up: {mine[0] / theirs[0]:.1f}x including compilation ({mine[2]:.1f} s of it)")
    print(f"          {run_only / theirs[0]:.1f}x for the compiled run alone ({run_only:.0f} env steps/s)")


if __name__ == "__main__":
    main()
