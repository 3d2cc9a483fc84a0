"""Table 2 and Figure 2 (§5.2): Vanilla, Projected and Ensembled DQN on MountainCar, CartPole and
Acrobot with barrier certificates.

3 tasks × 3 variants × seeds, each (task, variant) one jitted run vmapped over the seeds.
``cbfrl reproduce table2 [--seeds 5] [--out DIR]``. Besides the table, the run fits the paper's
accelerated safe-set classifier for each task and reports its false-safe rate.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Literal

import jax
import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from cbfrl import plots, records, sweep
from cbfrl.algos import dqn
from cbfrl.envs import control
from cbfrl.experiments import CASES, Cells, ner_spi_table

VARIANTS = ("vanilla", "projected", "ensembled")
TASKS = (control.mountain_car, control.cart_pole, control.acrobot)
# Table 2 of the paper (DESIGN.md §4): NER mean ± std, SPI; MountainCar, CartPole, Acrobot.
PAPER = {
    "vanilla": {"ner": [(0.953, 0.013), (0.994, 0.007), (0.824, 0.034)], "spi": [53.4, 56.8, 55.0]},
    "projected": {"ner": [(0.927, 0.034), (0.986, 0.018), (0.742, 0.025)], "spi": [91.8, 90.4, 87.2]},
    "ensembled": {"ner": [(0.953, 0.011), (0.996, 0.005), (0.851, 0.022)], "spi": [89.6, 95.2, 93.0]},
}

# Per-task settings, after the tuned DQN settings of rl-baselines3-zoo (network and update ratio
# smaller for this 2-core budget); MountainCar also explores with held random actions (εz-greedy).
AGENTS = {
    "MountainCar-v0": dqn.Config(
        total_steps=100_000,
        lr=4e-3,
        gamma=0.98,
        target_update=600,
        train_freq=2,
        exploration_fraction=0.2,
        eps_end=0.07,
        explore_repeat=30,
        eval_every=10_000,
    ),
    "CartPole-v1": dqn.Config(total_steps=50_000, eval_every=5_000),
    "Acrobot-v1": dqn.Config(
        total_steps=100_000,
        lr=6.3e-4,
        target_update=250,
        train_freq=2,
        exploration_fraction=0.12,
        eps_end=0.1,
        buffer_size=50_000,
        eval_every=10_000,
    ),
}


@dataclass(frozen=True)
class Table2(Cells):
    """Reproduce Table 2 and Figure 2: DQN variants on MountainCar, CartPole and Acrobot."""

    seeds: int = 5
    """Independent training runs per (task, variant)."""
    out: Path = Path("runs/table2")
    """Folder for the run record (record.json, curves.csv) and figure2.png."""
    seed: int = 0
    """Seed of the run keys (the same keys for every variant)."""
    last_evals: int = 3
    """The table's NER averages each run's last this-many evaluations."""
    steps_scale: float = 1.0
    """Multiplies every task's training budget (e.g. 0.1 for a quick look)."""
    tasks: tuple[Literal["MountainCar-v0", "CartPole-v1", "Acrobot-v1"], ...] = (
        "MountainCar-v0",
        "CartPole-v1",
        "Acrobot-v1",
    )
    """The rows of the table to run (all three by default)."""

    def __post_init__(self):
        if self.seeds < 1:
            raise ValueError(f"seeds must be ≥ 1, got {self.seeds}")
        if not self.tasks or len(set(self.tasks)) != len(self.tasks) or not set(self.tasks) <= set(AGENTS):
            raise ValueError(f"tasks must be distinct ids among {sorted(AGENTS)}, got {self.tasks}")
        super().__post_init__()
        if not self.steps_scale > 0:
            raise ValueError(f"steps_scale must be > 0, got {self.steps_scale}")
        for name, agent in AGENTS.items():
            if not 1 <= self.last_evals <= agent.n_evals:
                raise ValueError(f"last_evals must be in [1, evaluations of {name}], got {self.last_evals}")

    def agent(self, task_id: str, variant: str) -> dqn.Config:
        base = AGENTS[task_id]
        every = max(base.train_freq, int(base.eval_every * self.steps_scale) // base.train_freq * base.train_freq)
        return replace(base, variant=variant, total_steps=every * base.n_evals, eval_every=every)


def train_cell(job: tuple[Table2, str, str]) -> dqn.Metrics:
    """One cell of the table, ``(cfg, case, variant)``: the variant on the case's task over all
    seeds (one vmapped run), as numpy arrays."""
    cfg, case, variant = job
    task = TASKS[CASES.index(case)]()
    keys = jax.random.split(jax.random.key(cfg.seed), cfg.seeds)
    return jax.device_get(dqn.train_seeds(cfg.agent(task.name, variant), task, keys).metrics)


def run(cfg: Table2, console: Console | None = None) -> dict:
    """Train every (task, variant) over the seeds; write the record and figure; return the results."""
    console = console or Console()
    start = time.perf_counter()
    tasks = {case: make() for case, make in zip(CASES, TASKS, strict=True) if make().name in cfg.tasks}
    jobs = [(cfg, case, variant) for case in tasks for variant in VARIANTS]
    results: dict[str, dict[str, dict]] = {case: {} for case in tasks}
    with Progress(console=console, transient=True) as progress:
        task_bar = progress.add_task(f"Table 2: {len(tasks)} tasks × 3 variants", total=len(jobs) + len(tasks))

        def record(i: int, m: dqn.Metrics) -> None:
            _, case, variant = jobs[i]
            results[case][variant] = {
                "ner_final": np.asarray(m.ner[:, -cfg.last_evals :].mean(axis=1)).tolist(),
                "spi": np.asarray(dqn.spi(m)).tolist(),
                "violations": np.asarray(m.violations.sum(axis=1)).tolist(),
                "episodes": np.asarray(m.episodes.sum(axis=1)).tolist(),
                "correction_rate": (np.asarray(m.corrections.sum(axis=1)) / m.eval_step[:, -1]).tolist(),
                "empty_safe_set_steps": np.asarray(m.empty_safe_set.sum(axis=1)).tolist(),
                "eval_violation_rate": np.asarray(m.eval_violation_rate[:, -cfg.last_evals :].mean(axis=1)).tolist(),
                "eval_step": np.asarray(m.eval_step[0]).tolist(),
                "ner_curve": np.asarray(m.ner).tolist(),
                "return_curve": np.asarray(m.eval_return).tolist(),
            }
            progress.advance(task_bar)

        sweep.parallel_map(
            train_cell, jobs, backend=cfg.backend, workers=cfg.workers, ray_address=cfg.ray_address, on_done=record
        )
        classifiers = {}
        for case, task in tasks.items():
            threshold = dqn.Config().classifier_threshold
            params = dqn.fit_safe_classifier(task, jax.random.key(cfg.seed))
            rep = dqn.classifier_report(task, params, jax.random.key(cfg.seed + 1), threshold)
            classifiers[case] = {k: float(v) for k, v in rep._asdict().items()} | {"threshold": threshold}
            progress.advance(task_bar)
    results = {case: {v: results[case][v] for v in VARIANTS} for case in tasks}
    seconds = time.perf_counter() - start
    write_outputs(cfg, tasks, results, classifiers, seconds)
    console.print(table(results))
    for case, rep in classifiers.items():
        console.print(
            f"safe-set classifier {case} {tasks[case].name}: accuracy {rep['accuracy']:.3f}, "
            f"false-safe {rep['false_safe_rate']:.3%}, false-unsafe {rep['false_unsafe_rate']:.3%}"
        )
    console.print(f"{seconds:.1f} s; record, curves and figure in {cfg.out}/")
    return results


def write_outputs(cfg: Table2, tasks: dict, results: dict, classifiers: dict, seconds: float) -> None:
    """record.json (config, agents, per-evaluation metrics, versions), curves.csv, figure2.png."""
    cfg_dict = asdict(cfg)
    cfg_dict["out"] = str(cfg.out)
    agents = {t.name: {v: asdict(cfg.agent(t.name, v)) for v in VARIANTS} for t in tasks.values()}
    specs = {
        case: {"task": t.name, "horizon": t.horizon, "cbf_rate": t.cbf_rate, "r_low": t.r_low, "r_high": t.r_high}
        for case, t in tasks.items()
    }
    records.write_record(
        cfg.out / "record.json",
        "table2",
        {
            "config": cfg_dict,
            "agents": agents,
            "tasks": specs,
            "seeds": list(range(cfg.seeds)),
            "seconds": seconds,
            "results": results,
            "classifier": classifiers,
            "paper": PAPER,
        },
    )
    rows = [
        (case, variant, seed, step, ner, ret)
        for case, per_variant in results.items()
        for variant, r in per_variant.items()
        for seed, (ners, rets) in enumerate(zip(r["ner_curve"], r["return_curve"], strict=True))
        for step, ner, ret in zip(r["eval_step"], ners, rets, strict=True)
    ]
    records.write_csv(cfg.out / "curves.csv", ("case", "variant", "seed", "step", "ner", "return"), rows)
    panels = {
        f"{case} {t.name.split('-')[0]}": {
            f"{variant.capitalize()}-DQN": (r["eval_step"], np.asarray(r["ner_curve"]))
            for variant, r in results[case].items()
        }
        for case, t in tasks.items()
    }
    plots.learning_curves(
        panels,
        cfg.out / "figure2.png",
        xlabel="environment step",
        ylabel="normalised episodic return",
        title="Figure 2",
    )


def table(results: dict) -> Table:
    """Table 2 in the paper's layout: ours, with the paper's value in brackets."""
    return ner_spi_table("Table 2  DQN: ours [paper]", results, PAPER, {v: f"{v.capitalize()}-DQN" for v in VARIANTS})


def main(cfg: Table2) -> None:
    run(cfg)
