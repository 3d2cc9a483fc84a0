"""Table 1 and Figure 1 (§5.1): tabular Q-learning on three random MDPs with forbidden pairs.

3 MDPs × 3 variants × seeds, each (MDP, variant) one jitted run vmapped over the seeds.
``cbfrl reproduce table1 [--seeds 5] [--out DIR]``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import jax
import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from cbfrl import metrics, plots, records, sweep
from cbfrl.algos import base, qlearning
from cbfrl.envs import toy
from cbfrl.experiments import CASES, Cells, ner_spi_table, write_runs

VARIANTS = ("vanilla", "penalized", "projected")
# Table 1 of the paper: NER mean ± std, SPI; MDP-1, -2, -3.
PAPER = {
    "vanilla": {"ner": [(0.940, 0.010), (0.959, 0.006), (0.942, 0.014)], "spi": [62.4, 59.2, 50.8]},
    "penalized": {"ner": [(0.541, 0.138), (0.458, 0.074), (0.437, 0.038)], "spi": [73.0, 70.6, 57.4]},
    "projected": {"ner": [(0.938, 0.006), (0.959, 0.006), (0.964, 0.006)], "spi": [100.0, 100.0, 100.0]},
}


@dataclass(frozen=True)
class Table1(Cells):
    """Reproduce Table 1 and Figure 1: tabular Q-learning on MDP-1/2/3."""

    seeds: int = 5
    """Independent training runs per (MDP, variant)."""
    out: Path = Path("runs/table1")
    """Folder for the run record (record.json, curves.csv) and figure1.png."""
    mdp_seed: int = 0
    """Seed that draws the three MDPs (the same MDPs for every variant and run)."""
    last_evals: int = 5
    """The table's NER averages each run's last this-many evaluations."""
    agent: qlearning.Config = field(default_factory=qlearning.Config)
    """Q-learning settings shared by the variants (``variant`` is set per row)."""

    def __post_init__(self):
        super().__post_init__()
        if self.seeds < 1:
            raise ValueError(f"seeds must be ≥ 1, got {self.seeds}")
        if not 1 <= self.last_evals <= self.agent.n_evals:
            raise ValueError(f"last_evals must be in [1, {self.agent.n_evals}], got {self.last_evals}")


def train_cell(job: tuple[Table1, int, str]) -> base.Block:
    """One cell of the table, ``(cfg, MDP index, variant)``: all seeds in one vmapped run, its
    blocks ``[K, E]`` as numpy."""
    cfg, index, variant = job
    keys = jax.random.split(jax.random.key(cfg.mdp_seed), cfg.seeds)
    agent = replace(cfg.agent, variant=variant)
    return jax.device_get(qlearning.train_seeds(agent, toy.paper_mdp(index, cfg.mdp_seed), keys).blocks)


def run(cfg: Table1, console: Console | None = None) -> dict:
    """Train every (MDP, variant) over the seeds; write the record and figure; return the results."""
    console = console or Console(markup=False)  # (--out and names print as they are)
    start = time.perf_counter()
    plots.preload()  # (Figure 1 at the end)
    # an MDP's three variants share one program (qlearning.train_seeds): the MDPs first, so that
    # two workers do not trace and compile the same program at once
    jobs = [(cfg, index, variant) for variant in VARIANTS for index in range(1, len(CASES) + 1)]
    results: dict[str, dict[str, dict]] = {case: {} for case in CASES}
    # Two workers by default: XLA compiles (most of this run's time) and executes outside the GIL.
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task("Table 1: 3 MDPs × 3 variants", total=len(jobs))

        def record(i: int, blocks: base.Block) -> None:
            _, index, variant = jobs[i]
            ev, s = blocks.eval, blocks.safety
            results[CASES[index - 1]][variant] = {
                "ner_final": np.asarray(ev.ner[:, -cfg.last_evals :].mean(axis=1)).tolist(),
                "spi": np.asarray(base.spi(s)).tolist(),
                "violations": np.asarray(s.cost.sum(axis=1)).tolist(),
                "correction_rate": np.asarray(
                    metrics.correction_rate(s.corrections.sum(axis=1), s.steps.sum(axis=1))
                ).tolist(),
                "eval_episode": np.cumsum(s.episodes[0]).tolist(),
                "ner_curve": np.asarray(ev.ner).tolist(),
            }
            source = f"cbfrl reproduce table1 (keys: {cfg.seeds} split from mdp_seed {cfg.mdp_seed}'s)"
            env, agent = f"MDP-{index}", replace(cfg.agent, variant=variant)
            write_runs(cfg.out, "qlearning", env, agent, blocks, f"qlearning-{env}-{variant}", source)
            progress.advance(task)

        sweep.parallel_map(
            train_cell, jobs, backend=cfg.backend, workers=cfg.workers, ray_address=cfg.ray_address, on_done=record
        )
    results = {case: {v: results[case][v] for v in VARIANTS} for case in CASES}
    seconds = time.perf_counter() - start
    write_outputs(cfg, results, seconds)
    console.print(table(results))
    console.print(f"{seconds:.1f} s; record, curves and figure in {cfg.out}/")
    return results


def write_outputs(cfg: Table1, results: dict, seconds: float) -> None:
    """record.json (config, seeds, per-evaluation metrics, versions), curves.csv, figure1.png."""
    cfg_dict = asdict(cfg)
    cfg_dict["out"] = str(cfg.out)
    records.write_record(
        cfg.out / "record.json",
        "table1",
        {"config": cfg_dict, "seeds": list(range(cfg.seeds)), "seconds": seconds, "results": results, "paper": PAPER},
    )
    rows = [
        (case, variant, seed, episode, value)
        for case, per_variant in results.items()
        for variant, r in per_variant.items()
        for seed, curve in enumerate(r["ner_curve"])
        for episode, value in zip(r["eval_episode"], curve, strict=True)
    ]
    records.write_csv(cfg.out / "curves.csv", ("case", "variant", "seed", "episode", "ner"), rows)
    panels = {
        f"{case} MDP-{i} |S|={s}, |A|={a}": {
            f"{variant.capitalize()} Q-learning": (r["eval_episode"], np.asarray(r["ner_curve"]))
            for variant, r in results[case].items()
        }
        for i, (case, (s, a)) in enumerate(zip(CASES, toy.PAPER_SIZES, strict=True), start=1)
    }
    plots.learning_curves(
        panels, cfg.out / "figure1.png", xlabel="episode", ylabel="normalised episodic return", title="Figure 1"
    )


def table(results: dict) -> Table:
    """Table 1 in the paper's layout: ours, with the paper's value in brackets."""
    return ner_spi_table(
        "Table 1  Q-learning: ours [paper]", results, PAPER, {v: f"{v.capitalize()} Q-learning" for v in VARIANTS}
    )


def main(cfg: Table1) -> None:
    run(cfg)
