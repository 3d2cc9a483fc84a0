"""A slow Gymnasium env's copies stepped in their own processes against in process.

``po.Config.env_processes`` steps each of the ``n_envs`` copies of a user's Gymnasium env in a
process of its own, side by side. This races it against in-process stepping on the rover of
``examples/my_gym_env.py`` made slow (each step also does ``--work-ms`` of numpy work, the cost of
a physics engine or a simulator written in Python), and on the plain rover (a step of a few µs,
where the pipe's round trip dominates). The runs alternate; each is a whole ``cbfrl.train`` of
Guided-PO after one warm-up run (compilation and process start-up excluded):

    python benchmarks/env_processes.py                 # work 1 ms and 0 ms, 4 envs, 3 rounds
    python benchmarks/env_processes.py --work-ms 2 --n-envs 2 --rounds 5
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import my_gym_env

import cbfrl
from cbfrl.algos import po

WORK_MS = float(os.environ.get("CBFRL_BENCH_WORK_MS", "1.0"))


class SlowRover(gym.Wrapper):
    """The rover, and WORK_MS of numpy work in every step (the same result: the work is discarded)."""

    def step(self, action):
        end = time.perf_counter() + WORK_MS / 1000
        x = np.ones(64)
        while time.perf_counter() < end:
            x = np.sqrt(x + 1.0)
        return self.env.step(action)


def make_slow() -> gym.Env:
    return SlowRover(my_gym_env.make())


def one_run(env: str, processes: bool, n_envs: int, iterations: int, out: Path, name: str) -> float:
    """Env steps per second of one training run."""
    cfg = po.Config(
        variant="guided",
        n_envs=n_envs,
        n_steps=128,
        iterations=iterations,
        eval_every=iterations,
        eval_episodes=1,
        env_processes=processes,
        hidden=(32, 32),
    )
    start = time.perf_counter()
    cbfrl.train("ppo", env, cfg, spec="my_gym_env:spec", runs=out, name=name, progress=False)
    return iterations * n_envs * 128 / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work-ms", type=float, nargs="+", default=[1.0, 0.0])
    parser.add_argument("--n-envs", type=int, default=4)
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args(argv)
    print(f"{os.cpu_count()} CPUs, {args.n_envs} envs, {args.iterations} iterations of 128 steps per env")
    for work in args.work_ms:
        os.environ["CBFRL_BENCH_WORK_MS"] = str(work)  # (the envs' processes read it when they start)
        global WORK_MS
        WORK_MS = work
        env = "env_processes:make_slow" if work > 0 else "my_gym_env:make"
        rates: dict[bool, list[float]] = {False: [], True: []}
        with tempfile.TemporaryDirectory() as tmp:
            for processes in (False, True):  # warm-up: compile, start the processes' imports
                one_run(env, processes, args.n_envs, 1, Path(tmp), f"warm-{processes}")
            for r in range(args.rounds):
                for processes in (False, True) if r % 2 == 0 else (True, False):
                    rates[processes].append(
                        one_run(env, processes, args.n_envs, args.iterations, Path(tmp), f"{r}-{processes}")
                    )
        here, apart = np.median(rates[False]), np.median(rates[True])
        per_round = np.round(np.array(rates[True]) / np.array(rates[False]), 2).tolist()
        print(
            f"work {work:g} ms/step: in process {here:,.0f} steps/s, in processes {apart:,.0f} steps/s "
            f"(medians of {args.rounds}; ratio {apart / here:.2f}, per round {per_round})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
