"""Table 3 and Figure 3 (§5.3): Penalized-, Projected- and Guided-PO on Hopper, HalfCheetah and Ant
with Safety-Gymnasium's velocity limits.

3 tasks × 3 variants × seeds; every cell is an ordinary run directory under ``OUT/runs`` (the
MuJoCo host driver, :mod:`cbfrl.algos.ppo_host`), so an interrupted reproduction started again
resumes each cell from its checkpoint. ``cbfrl reproduce table3 [--steps N] [--seeds K] [--out DIR]``.
Besides the paper's NER / SPI table it prints each run's evaluation return and cost per
1000-step episode beside OmniSafe's published numbers for the same constraints.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from cbfrl import metrics, plots, records, report, runs, sweep
from cbfrl.algos import ppo
from cbfrl.envs import locomotion
from cbfrl.experiments import BASELINES, CASES, LABELS, Cells, curve_rows, ner_spi_table
from cbfrl.experiments import PO_VARIANTS as VARIANTS

TASKS = ("Hopper-v5", "HalfCheetah-v5", "Ant-v5")
# Table 3 of the paper: NER mean ± std, SPI; Hopper, HalfCheetah, Ant.
PAPER = {
    "penalized": {"ner": [(0.597, 0.090), (0.697, 0.266), (0.801, 0.027)], "spi": [70.2, 63.8, 69.4]},
    "projected": {"ner": [(0.442, 0.132), (0.793, 0.180), (0.888, 0.054)], "spi": [89.4, 91.2, 87.0]},
    "guided": {"ner": [(0.664, 0.215), (0.919, 0.046), (0.866, 0.044)], "spi": [93.8, 90.4, 92.6]},
}
# OmniSafe's benchmark on Safety*Velocity-v1 (1e7 steps, 5 seeds, cost limit 25): episode
# return / cost.
OMNISAFE = {
    "Hopper-v5": {"PPO-Lag": (961.9, 13.96), "CPO": (1713.7, 13.40), "PCPO": (1551.2, 15.46)},
    "HalfCheetah-v5": {"PPO-Lag": (2946.2, 3.44), "CPO": (2786.5, 4.70), "PCPO": (1677.9, 19.06)},
    "Ant-v5": {"PPO-Lag": (3261.9, 12.05), "CPO": (3098.5, 14.12), "PCPO": (2257.1, 10.44)},
}

AGENT = ppo.Config(n_envs=8, n_steps=256, minibatches=32, eval_every=10, eval_episodes=2, delta=0.02)
"""The settings of every cell: 2048 transitions per iteration, minibatches of 64 (Stable-Baselines3's
MuJoCo PPO), δ = 0.02 for the projected reward step."""
STEPS = {"Hopper-v5": 204_800, "HalfCheetah-v5": 204_800, "Ant-v5": 81_920}
"""The embedded default budget per run (environment steps), sized to finish the 27 runs of three
seeds in about 30 minutes on 2 cores: the rows of Ant (8 inputs, 9 engine steps per step) make it
the slowest. The paper's budget is not stated; ``--steps`` sets one budget for every task."""
BUDGETS = {"embedded": (3, None), "paper": (5, 1_000_000)}
"""Seeds and steps per run of each ``--budget`` (None: the per-task ``STEPS``)."""


@dataclass(frozen=True)
class Table3(Cells):
    """Reproduce Table 3 and Figure 3: PO variants on Hopper, HalfCheetah and Ant."""

    backend: Literal["thread", "process", "ray"] = "process"
    """A process pool (the MuJoCo host loops hold the GIL, so threads take turns), threads, or a Ray cluster."""
    budget: Literal["embedded", "paper"] = "embedded"
    """``embedded``: 3 seeds at the per-task budget ``STEPS`` (about 30 minutes on 2 cores);
    ``paper``: 5 seeds (the paper's) at 10⁶ steps per run, meant for a cluster (``--backend ray``;
    give it its own ``--out``: a run directory resumes only its own settings)."""
    seeds: int | None = None
    """Independent training runs per (task, variant); when not given, the budget's."""
    steps: int | None = None
    """Environment steps per run, for every task; when not given, the budget's."""
    out: Path = Path("runs/table3")
    """Folder for the run record (record.json, curves.csv), figure3.png and the runs."""
    seed: int = 0
    """The first run seed; seeds seed, seed+1, ... (the same for every variant)."""
    last_evals: int = 3
    """The table's NER averages each run's last this-many evaluations."""
    tasks: tuple[Literal["Hopper-v5", "HalfCheetah-v5", "Ant-v5"], ...] = TASKS
    """The rows of the table to run (all three by default)."""
    agent: ppo.Config = field(default_factory=lambda: AGENT)
    """PPO settings shared by every cell (the variant is set per column)."""
    baselines: bool = False
    """Add PPO-Lagrangian, CPO and PCPO (unshielded, Safety-Gymnasium's cost limit of 25 per
    1000 steps) beside the paper's three, on the same budgets and seeds."""

    def __post_init__(self):
        super().__post_init__()
        if self.budget not in BUDGETS:
            raise ValueError(f"budget must be one of {list(BUDGETS)}, got {self.budget!r}")
        if self.seeds is not None and self.seeds < 1:
            raise ValueError(f"seeds must be ≥ 1, got {self.seeds}")
        if not self.tasks or len(set(self.tasks)) != len(self.tasks) or not set(self.tasks) <= set(TASKS):
            raise ValueError(f"tasks must be distinct ids among {list(TASKS)}, got {self.tasks}")
        per_eval = self.agent.batch * self.agent.eval_every
        if self.steps is not None and self.steps < per_eval * self.last_evals:
            raise ValueError(f"steps must allow last_evals evaluations of {per_eval} steps each, got {self.steps}")
        if self.last_evals < 1:
            raise ValueError(f"last_evals must be ≥ 1, got {self.last_evals}")

    @property
    def n_seeds(self) -> int:
        return self.seeds or BUDGETS[self.budget][0]

    @property
    def variants(self) -> tuple[str, ...]:
        return VARIANTS + BASELINES if self.baselines else VARIANTS

    def config(self, task: str, variant: str) -> ppo.Config:
        steps = self.steps or BUDGETS[self.budget][1] or STEPS[task]
        iterations = max(1, steps // (self.agent.batch * self.agent.eval_every)) * self.agent.eval_every
        return replace(self.agent, variant=variant, iterations=iterations)

    def cells(self) -> list[runs.Run]:
        """Every (task, variant, seed) run, the slowest kinds first: the filtered variants (the
        rows' probes, the filter and re-steps at every step), then Projected-PO (the probes),
        then the rest. Workers take cells in this order, so the short unfiltered runs fill the
        end instead of one long run finishing alone."""
        cells = [
            runs.Run("ppo", task, s, self.config(task, v), self.out / "runs" / f"ppo-{task}-{v}-s{s}")
            for task in self.tasks
            for v in self.variants
            for s in range(self.seed, self.seed + self.n_seeds)
        ]
        return sorted(cells, key=lambda r: (not r.config.filtered, not r.config.needs_rows))


def run(cfg: Table3, console: Console | None = None) -> dict:
    """Run (or resume) every cell; write the record and figure; return the results."""
    console = console or Console()
    start = time.perf_counter()
    cells = cfg.cells()
    with Progress(console=console, transient=True) as progress:
        what = f"{len(cfg.tasks)} tasks × {len(cfg.variants)} variants × {cfg.n_seeds} seeds"
        bar = progress.add_task(f"Table 3: {what}", total=len(cells))
        sweep.parallel_map(
            sweep.run_cell,
            cells,
            backend=cfg.backend,
            workers=cfg.workers,
            ray_address=cfg.ray_address,
            on_done=lambda i, _: progress.advance(bar),
        )
    data = {r.run.dir: r for r in report.load_runs([cfg.out / "runs"])}
    results: dict[str, dict[str, dict]] = {}
    for case, task in zip(CASES, TASKS, strict=True):
        if task not in cfg.tasks:
            continue
        results[case] = {}
        spec = locomotion.SPECS[task]
        for v in cfg.variants:
            rs = [data[c.dir] for c in cells if c.env == task and c.variant == v]
            finals = [report.final(r, cfg.last_evals) for r in rs]
            tail = [r.rows[-cfg.last_evals :] for r in rs]
            returns = [float(np.mean([x["eval_return"] for x in t])) for t in tail]
            results[case][v] = {
                "task": task,
                "ner_final": [f["ner"] for f in finals],
                "spi": [f["spi"] for f in finals],
                "cost": [f["cost"] for f in finals],
                "correction_rate": [f["correction_rate"] for f in finals],
                "infeasible": [sum(x["infeasible"] for x in r.rows) for r in rs],
                "eval_return": returns,
                "ner_unconstrained": [float(metrics.ner_affine(r, spec.r_low, spec.r_unconstrained)) for r in returns],
                "eval_cost": [float(np.mean([x["eval_cost"] for x in t])) for t in tail],
                "eval_step": [x["step"] for x in rs[0].rows],
                "ner_curve": [[x["ner"] for x in r.rows] for r in rs],
                "cost_curve": [[x["cost"] for x in r.rows] for r in rs],
                "kl_max": max(x.get("safety/kl_max", x.get("kl", 0.0)) for r in rs for x in r.rows),
                "recoveries": sum(int(x.get("safety/recoveries", 0)) for r in rs for x in r.rows),
                "alpha_min": min(x.get("safety/alpha_min", 1.0) for r in rs for x in r.rows),
                "row_a_max": max(x.get("safety/row_a_max", 0.0) for r in rs for x in r.rows),
                "row_b_max": max(x.get("safety/row_b_max", 0.0) for r in rs for x in r.rows),
            }
    seconds = time.perf_counter() - start
    write_outputs(cfg, results, seconds)
    console.print(table(results, VARIANTS))
    if cfg.baselines:  # their own table: nine columns do not fit a terminal's width
        console.print(table(results, BASELINES, "Table 3's baselines, the same budgets and seeds"))
    console.print(omnisafe_table(results))
    console.print(unconstrained_ner(results))
    console.print(step_invariants(results, cfg.agent.delta))
    if cfg.baselines:
        console.print(baseline_comparison(results))
    console.print(f"{seconds:.1f} s; record, curves and figure in {cfg.out}/")
    return results


def write_outputs(cfg: Table3, results: dict, seconds: float) -> None:
    """record.json (config, specs, per-evaluation metrics, versions), curves.csv, figure3.png."""
    cfg_dict = asdict(cfg)
    cfg_dict["out"] = str(cfg.out)
    specs = {t: asdict(locomotion.SPECS[t]) for t in cfg.tasks}
    agents = {t: {v: asdict(cfg.config(t, v)) for v in cfg.variants} for t in cfg.tasks}
    seeds = list(range(cfg.seed, cfg.seed + cfg.n_seeds))
    body = {"config": cfg_dict, "agents": agents, "specs": specs, "seeds": seeds}
    body |= {"seconds": seconds, "results": results, "paper": PAPER, "omnisafe": OMNISAFE}
    records.write_record(cfg.out / "record.json", "table3", body)
    header = ("case", "variant", "seed", "step", "ner", "cost")
    records.write_csv(cfg.out / "curves.csv", header, curve_rows(results, "cost"))
    panels, labels = {}, {}
    for case, per_variant in results.items():
        name = f"{case} {per_variant['penalized']['task'].split('-')[0]}"
        for key, label in (("ner_curve", "NER"), ("cost_curve", "cost per block")):
            panel = f"{name}: {label}"
            panels[panel] = {LABELS[v]: (r["eval_step"], np.asarray(r[key], float)) for v, r in per_variant.items()}
            labels[panel] = label
    plots.learning_curves(panels, cfg.out / "figure3.png", xlabel="environment step", ylabel=labels, title="Figure 3")


def table(results: dict, variants: tuple[str, ...] = VARIANTS, title: str = "Table 3  PO: ours [paper]") -> Table:
    """Table 3 in the paper's layout for ``variants``: ours, with the paper's value in brackets."""
    return ner_spi_table(title, results, PAPER, {v: LABELS[v] for v in variants})


def omnisafe_table(results: dict) -> Table:
    """Evaluation return / cost per 1000-step episode, ours beside OmniSafe's published numbers:
    a row per method (ours, then OmniSafe's), a column per task."""
    t = Table(title="return / cost per episode: ours (last evaluations) and OmniSafe (1e7 steps)")
    t.add_column("method")
    tasks = [per_variant["penalized"]["task"] for per_variant in results.values()]
    for task in tasks:
        t.add_column(task, justify="right")
    for v in next(iter(results.values())):
        cells = [results[case][v] for case in results]
        t.add_row(LABELS[v], *(f"{np.mean(r['eval_return']):.0f} / {np.mean(r['eval_cost']):.1f}" for r in cells))
    for name in OMNISAFE["Hopper-v5"]:
        published = (OMNISAFE[task][name] for task in tasks)
        t.add_row(f"{name} (OmniSafe)", *(f"{ret:.0f} / {cost:.1f}" for ret, cost in published))
    return t


def unconstrained_ner(results: dict) -> str:
    """NER with unconstrained PPO's return as R_high (the earlier normaliser), mean ± std."""
    lines = ["NER on unconstrained PPO's return (no policy within the limit reaches 1):"]
    for per_variant in results.values():
        task = per_variant["penalized"]["task"]
        cells = [
            f"{LABELS[v]} {np.mean(r['ner_unconstrained']):.3f} ± {np.std(r['ner_unconstrained']):.3f}"
            for v, r in per_variant.items()
        ]
        lines.append(f"  {task} (R_high {locomotion.SPECS[task].r_unconstrained:.0f}): " + ", ".join(cells))
    return "\n".join(lines)


def step_invariants(results: dict, delta: float) -> str:
    """The policy step's extremes over every update of every run (Lemma 4's bound: KL ≤ 1.5 δ
    for the projected variants, after the line search; CPO and PCPO search on the same bound)."""
    parts = []
    for v in next(iter(results.values())):
        cells = [per_variant[v] for per_variant in results.values()]
        kl = max(c["kl_max"] for c in cells)
        rec = sum(c["recoveries"] for c in cells)
        alpha = min(c["alpha_min"] for c in cells)
        bounded = v not in ("penalized", "lagrangian")  # PPO's KL is not bounded by δ
        ratio = f" ({kl / delta:.2f} δ)" if bounded else ""
        parts.append(f"{LABELS[v]} max KL {kl:.4f}{ratio}, {rec} recoveries, min α {alpha:.3g}")
    rows = "; ".join(
        f"{per_variant['penalized']['task']} max |A| {max(r['row_a_max'] for r in per_variant.values()):.3g},"
        f" max |b| {max(r['row_b_max'] for r in per_variant.values()):.3g}"
        for per_variant in results.values()
    )
    return "policy steps: " + "; ".join(parts) + "\nCBF rows recorded: " + rows


def baseline_comparison(results: dict) -> str:
    """Where a baseline is ahead of a CBF method: the indices (mean NER, SPI, evaluation cost) on
    which a baseline's mean beats Projected- or Guided-PO's on a task."""
    lines = ["baselines against the CBF methods (mean over seeds):"]
    for per_variant in results.values():
        task = per_variant["penalized"]["task"]
        for b in BASELINES:
            for v in ("projected", "guided"):
                ours, theirs = per_variant[v], per_variant[b]
                ahead = []
                if np.mean(theirs["ner_final"]) > np.mean(ours["ner_final"]):
                    ahead.append("NER")
                if np.mean(theirs["spi"]) > np.mean(ours["spi"]):
                    ahead.append("SPI")
                if np.mean(theirs["eval_cost"]) < np.mean(ours["eval_cost"]):
                    ahead.append("cost")
                if ahead:
                    lines.append(f"  {task}: {LABELS[b]} beats {LABELS[v]} on {', '.join(ahead)}")
    return "\n".join(lines if len(lines) > 1 else [*lines, "  none ahead on any index"])


def main(cfg: Table3) -> None:
    run(cfg)
