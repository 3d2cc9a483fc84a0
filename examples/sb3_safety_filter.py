"""Stable-Baselines3 PPO on continuous-force CartPole, with and without cbfrl's SafetyFilter.

    pip install -e '.[sb3]'      # on a CPU-only machine, install torch's CPU build first
    python examples/sb3_safety_filter.py [--steps 20000] [--seed 0] [--out runs/sb3_safety_filter.png]

The agent is SB3's PPO, unchanged; the filter is one wrapper around the env. The safety spec keeps
the pole's angle 0.1 s ahead within 6° (``cbfrl.envs.control.cart_pole(position_band=False)``),
half of CartPole's own failure angle; a violation ends the episode. Without the filter PPO
violates in nearly every episode while it learns; with it, under the exact model, it does not:
with a continuous force these rows form an invariant set, so the projection is never infeasible.
(With the position rows of Table 2 added it can be: a cart at its limit may need to tilt the pole
past its band to turn back. The counter would show those steps.)
"""

from __future__ import annotations

import argparse
import io
from pathlib import Path

import gymnasium as gym
import numpy as np

from cbfrl.envs.control import ControlEnv, cart_pole
from cbfrl.records import write_atomic
from cbfrl.wrappers import SafetyFilter


class Counter(gym.Wrapper):
    """Counts violations (``info["cost"]``), infeasible projections and episodes as training runs."""

    def __init__(self, env):
        super().__init__(env)
        self.steps = 0
        self.violation_steps: list[int] = []
        self.infeasible = 0
        self.episodes = 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        if info.get("cost", 0.0) > 0:
            self.violation_steps.append(self.steps)
        self.infeasible += not info.get("feasible", True)
        self.episodes += terminated or truncated
        return obs, reward, terminated, truncated, info


def train(filtered: bool, steps: int, seed: int) -> Counter:
    """Train PPO for ``steps`` env steps; return the counter (violations, infeasible steps, episodes)."""
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    env = ControlEnv(cart_pole(position_band=False), continuous=True)
    env = Counter(SafetyFilter(env) if filtered else env)
    model = PPO("MlpPolicy", env, n_steps=512, batch_size=64, seed=seed, device="cpu", verbose=0)
    model.learn(total_timesteps=steps)
    return env


def figure(runs: dict[str, Counter], steps: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for label, c in runs.items():
        x = np.concatenate([[0], c.violation_steps, [steps]])
        y = np.concatenate([[0], np.arange(1, len(c.violation_steps) + 1), [len(c.violation_steps)]])
        ax.step(x, y, where="post", label=f"{label}: {len(c.violation_steps)} violations", lw=1.6)
    ax.set_xlabel("training step")
    ax.set_ylabel("violations so far")
    ax.set_title("SB3 PPO on CartPole (continuous force)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    write_atomic(path, buf.getvalue())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/sb3_safety_filter.png"))
    args = parser.parse_args()
    if args.steps < 1:
        parser.error("--steps must be ≥ 1")
    runs = {"PPO": train(False, args.steps, args.seed), "PPO + SafetyFilter": train(True, args.steps, args.seed)}
    print(f"{'':20s} {'episodes':>9s} {'violations':>11s} {'infeasible steps':>17s}")
    for label, c in runs.items():
        print(f"{label:20s} {c.episodes:9d} {len(c.violation_steps):11d} {c.infeasible:17d}")
    figure(runs, args.steps, args.out)
    print(f"figure: {args.out}")


if __name__ == "__main__":
    main()
