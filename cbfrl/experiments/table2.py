"""Table 2 and Figure 2 (§5.2): Vanilla, Projected and Ensembled DQN on MountainCar, CartPole and
Acrobot with barrier certificates.

3 tasks × 3 variants × seeds, each (task, variant) one jitted run vmapped over the seeds.
``cbfrl reproduce table2 [--seeds 5] [--out DIR]``. Besides the table, the run fits the paper's
accelerated safe-set classifier for each task and reports its false-safe rate.

Two optional columns check the settings: ``--unconstrained`` adds Vanilla-DQN on the task without
its barrier (the tuned source's own problem), ``--compare-targets`` adds Ensembled-DQN under every
ensemble target rule (:attr:`cbfrl.algos.dqn.Config.ensemble_target`) beside the default one, and
with a⊥ picked by the online Q⁰ (:attr:`cbfrl.algos.dqn.Config.ensemble_select`).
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

from cbfrl import metrics, plots, records, sweep
from cbfrl.algos import base, dqn
from cbfrl.algos.dqn import learner
from cbfrl.envs import control
from cbfrl.envs.base import SafeTask
from cbfrl.experiments import CASES, Cells, curve_rows, ner_spi_table, write_runs

VARIANTS = ("vanilla", "projected", "ensembled")
TASKS = (control.mountain_car, control.cart_pole, control.acrobot)


def mountain_car_unconstrained() -> SafeTask:
    """MountainCar without its barrier, the unconstrained column's task."""
    return control.discrete(control.mountain_car().without_barrier())


def cart_pole_unconstrained() -> SafeTask:
    """CartPole without its barrier, the unconstrained column's task."""
    return control.discrete(control.cart_pole().without_barrier())


def acrobot_unconstrained() -> SafeTask:
    """Acrobot without its barrier, the unconstrained column's task."""
    return control.discrete(control.acrobot().without_barrier())


UNCONSTRAINED = {
    "MountainCar-v0": f"{__name__}:mountain_car_unconstrained",
    "CartPole-v1": f"{__name__}:cart_pole_unconstrained",
    "Acrobot-v1": f"{__name__}:acrobot_unconstrained",
}
"""The unconstrained column's tasks by env id, as the import paths its run directories store."""
# Table 2 of the paper: NER mean ± std, SPI; MountainCar, CartPole, Acrobot.
PAPER = {
    "vanilla": {"ner": [(0.953, 0.013), (0.994, 0.007), (0.824, 0.034)], "spi": [53.4, 56.8, 55.0]},
    "projected": {"ner": [(0.927, 0.034), (0.986, 0.018), (0.742, 0.025)], "spi": [91.8, 90.4, 87.2]},
    "ensembled": {"ner": [(0.953, 0.011), (0.996, 0.005), (0.851, 0.022)], "spi": [89.6, 95.2, 93.0]},
}

# Per-task settings: rl-baselines3-zoo's tuned DQN hyperparameters (hyperparams/dqn.yml: step size,
# batch, buffer, start, γ, target period, training phase and its gradient steps, ε schedule) and
# ten evaluations per run. The zoo's 256-256 networks would cost the ensemble's six about 25
# minutes here: CartPole and Acrobot learn as well with 64-64, Acrobot with half the zoo's
# gradient steps; MountainCar, which needs the width, gets one layer of 256 on inputs scaled to
# [−1, 1], explores with held random actions and trains 144k steps instead of 120k (docs/reproduction.md's
# Table 2 section has the measurements).
AGENTS = {
    "MountainCar-v0": dqn.Config(
        total_steps=144_000,
        eval_every=14_400,
        hidden=(256,),
        obs_box=(-1.2, -0.07, 0.6, 0.07),
        explore_repeat=30,
        lr=4e-3,
        batch_size=128,
        buffer_size=10_000,
        learning_starts=1_000,
        gamma=0.98,
        target_update=600,
        train_freq=16,
        gradient_steps=8,
        exploration_fraction=0.2,
        eps_end=0.07,
    ),
    "CartPole-v1": dqn.Config(
        total_steps=51_200,
        eval_every=5_120,
        lr=2.3e-3,
        batch_size=64,
        buffer_size=100_000,
        learning_starts=1_000,
        gamma=0.99,
        target_update=10,
        train_freq=256,
        gradient_steps=128,
        exploration_fraction=0.16,
        eps_end=0.04,
    ),
    "Acrobot-v1": dqn.Config(
        total_steps=100_000,
        eval_every=10_000,
        lr=6.3e-4,
        batch_size=128,
        buffer_size=50_000,
        learning_starts=0,
        gamma=0.99,
        target_update=250,
        train_freq=4,
        gradient_steps=2,
        exploration_fraction=0.12,
        eps_end=0.1,
    ),
}
RULES = ("min", "pair", "mean")
"""The ensemble target rules that ``--compare-targets`` runs side by side."""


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
    unconstrained: bool = False
    """Also run Vanilla-DQN on each task without its barrier (column ``unconstrained``)."""
    compare_targets: bool = False
    """Also run Ensembled-DQN under every target rule (columns ``ensembled-min`` and so on) and with
    a⊥ picked by the online Q⁰ (``ensembled-online``)."""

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

    def columns(self) -> tuple[str, ...]:
        """The cells per task: the paper's three variants, then the optional checks."""
        extra = ("unconstrained",) if self.unconstrained else ()
        checks = tuple(f"ensembled-{rule}" for rule in (*RULES, "online")) if self.compare_targets else ()
        return VARIANTS + extra + checks

    def agent(self, task_id: str, column: str) -> dqn.Config:
        """The settings of one cell: the task's, the column's variant and rule, the scaled budget."""
        tuned = AGENTS[task_id]
        every = tuned.train_freq * max(1, round(tuned.eval_every * self.steps_scale / tuned.train_freq))
        variant, _, rule = column.partition("-")
        changes = {"ensemble_select": "online"} if rule == "online" else {"ensemble_target": rule} if rule else {}
        variant = "vanilla" if variant == "unconstrained" else variant
        return replace(tuned, variant=variant, total_steps=every * tuned.n_evals, eval_every=every, **changes)


def train_cell(job: tuple[Table2, str, str]) -> tuple[base.Block, float]:
    """One cell of the table, ``(cfg, case, column)``: the column's agent on the case's task over
    all seeds (one vmapped run), as numpy arrays, and its wall time in seconds (compilation
    included)."""
    cfg, case, column = job
    start = time.perf_counter()
    task = TASKS[CASES.index(case)]()
    if column == "unconstrained":
        task = task.without_barrier()
    keys = jax.random.split(jax.random.key(cfg.seed), cfg.seeds)
    metrics = jax.device_get(learner.train_seeds(cfg.agent(task.name, column), control.discrete(task), keys).metrics)
    return metrics, time.perf_counter() - start


def run(cfg: Table2, console: Console | None = None) -> dict:
    """Train every (task, variant) over the seeds; write the record and figure; return the results."""
    console = console or Console(markup=False)  # (--out and names print as they are)
    start = time.perf_counter()
    tasks = {case: make() for case, make in zip(CASES, TASKS, strict=True) if make().name in cfg.tasks}
    columns = cfg.columns()
    # the Ensembled column already is its task's default rule: --compare-targets reuses it
    same = {case: f"ensembled-{AGENTS[t.name].ensemble_target}" for case, t in tasks.items()}
    jobs = [(cfg, case, column) for case in tasks for column in columns if column != same[case]]
    results: dict[str, dict[str, dict]] = {case: {} for case in tasks}
    with Progress(console=console, transient=True) as progress:
        task_bar = progress.add_task(
            f"Table 2: {len(tasks)} tasks × {len(columns)} columns × {cfg.seeds} seeds", total=len(jobs) + len(tasks)
        )

        def record(i: int, out: tuple[base.Block, float]) -> None:
            (_, case, variant), (m, cell_seconds) = jobs[i], out
            ev, s = m.eval, m.safety
            results[case][variant] = {
                "seconds": cell_seconds,
                "ner_final": np.asarray(ev.ner[:, -cfg.last_evals :].mean(axis=1)).tolist(),
                "spi": np.asarray(base.spi(s)).tolist(),
                "violations": np.asarray(s.cost.sum(axis=1)).tolist(),
                "episodes": np.asarray(s.episodes.sum(axis=1)).tolist(),
                "correction_rate": metrics.correction_rate(s.corrections.sum(axis=1), ev.step[:, -1], xp=np).tolist(),
                "empty_safe_set_steps": np.asarray(s.infeasible.sum(axis=1)).tolist(),
                "eval_violation_rate": np.asarray(ev.violation_rate[:, -cfg.last_evals :].mean(axis=1)).tolist(),
                "eval_step": np.asarray(ev.step[0]).tolist(),
                "ner_curve": np.asarray(ev.ner).tolist(),
                "return_curve": np.asarray(ev.ret).tolist(),
            }
            name = tasks[case].name
            env = UNCONSTRAINED[name] if variant == "unconstrained" else name
            source = f"cbfrl reproduce table2 (keys: {cfg.seeds} split from seed {cfg.seed}'s)"
            write_runs(cfg.out, "dqn", env, cfg.agent(name, variant), m, f"dqn-{name}-{variant}", source)
            progress.advance(task_bar)

        sweep.parallel_map(
            train_cell, jobs, backend=cfg.backend, workers=cfg.workers, ray_address=cfg.ray_address, on_done=record
        )
        classifiers = {}
        for case, task in tasks.items():
            threshold = dqn.Config().classifier_threshold
            params = learner.fit_safe_classifier(task, jax.random.key(cfg.seed))
            rep = learner.classifier_report(task, params, jax.random.key(cfg.seed + 1), threshold)
            classifiers[case] = {k: float(v) for k, v in rep._asdict().items()} | {"threshold": threshold}
            progress.advance(task_bar)
    for case in tasks:
        if same[case] in columns:
            results[case][same[case]] = results[case]["ensembled"]
    results = {case: {column: results[case][column] for column in columns} for case in tasks}
    seconds = time.perf_counter() - start
    write_outputs(cfg, tasks, results, classifiers, seconds)
    console.print(table(results))
    if len(columns) > len(VARIANTS):
        console.print(checks_table(results, columns[len(VARIANTS) :]))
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
    agents = {t.name: {column: asdict(cfg.agent(t.name, column)) for column in cfg.columns()} for t in tasks.values()}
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
    header = ("case", "variant", "seed", "step", "ner", "return")
    records.write_csv(cfg.out / "curves.csv", header, curve_rows(results, "return"))
    panels = {
        f"{case} {t.name.split('-')[0]}": {
            f"{variant.capitalize()}-DQN": (r["eval_step"], np.asarray(r["ner_curve"]))
            for variant, r in results[case].items()
            if variant in VARIANTS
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


def checks_table(results: dict, columns: tuple[str, ...]) -> Table:
    """The optional columns: NER (mean ± std over seeds) and SPI per task."""
    t = Table(title="Table 2 checks: NER mean ± std over seeds, SPI")
    t.add_column("Case")
    for column in columns:
        t.add_column(column, justify="right")
    for case, per_column in results.items():
        cells = []
        for column in columns:
            ner = np.asarray(per_column[column]["ner_final"])
            cells.append(f"{ner.mean():.3f} ± {ner.std():.3f}, {np.mean(per_column[column]['spi']):.1f}")
        t.add_row(case, *cells)
    return t


def main(cfg: Table2) -> None:
    run(cfg)
