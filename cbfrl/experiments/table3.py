"""Table 3 and Figure 3 (§5.3): Penalized-, Projected- and Guided-PO on Hopper, HalfCheetah and Ant
with Safety-Gymnasium's velocity limits.

3 tasks × 3 variants × seeds; every cell is an ordinary run directory under ``OUT/runs`` (the
MuJoCo host driver, :mod:`cbfrl.algos.po.host_driver`), so an interrupted reproduction started again
resumes each cell from its checkpoint. ``cbfrl reproduce table3`` is the table (5 seeds × 10⁶
steps per run, with progress and an estimate of the time left); ``--budget quick`` a short look;
``--steps N``, ``--seeds K`` and ``--out DIR`` change either. Besides the paper's NER / SPI table
it prints what the field reports: each method's evaluation return and cost per 1000-step episode
and its training cost, beside OmniSafe's published rows for the same limits and each task's
zero-input floor; each column's NER minus Penalized-PO's with its Welch 95 % interval; and each
seed's numbers.
"""

from __future__ import annotations

import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
from rich.console import Console
from rich.progress import Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from rich.text import Text

from cbfrl import metrics, plots, records, report, runs, stats, sweep
from cbfrl.algos import po
from cbfrl.envs import locomotion
from cbfrl.experiments import BASELINES, CASES, Cells, curve_rows, ner_spi_table
from cbfrl.experiments import LABELS as PO_LABELS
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

PAPER_FORMS = {"projected-36": "projected", "guided-32": "guided"}
"""``--paper-forms``' columns and the variant each is a form of: Projected-PO exactly as eq (36)
(c = 0, the expected margin, the step as it comes: no line search) and Guided-PO as eq (32)-(34)
(φ the sum of every previous compensation, decay 1, its RL part moved by that step)."""
LABELS = PO_LABELS | {"projected-36": "Projected-PO (36)", "guided-32": "Guided-PO (32)"}
"""Each column's header."""

AGENT = po.Config(n_envs=8, n_steps=256, minibatches=32, eval_every=10, eval_episodes=2, delta=0.02)
"""The settings of every cell: 2048 transitions per iteration, minibatches of 64 (Stable-Baselines3's
MuJoCo PPO), δ = 0.02 for the projected reward step."""
TASK_AGENT: dict[str, dict] = {"Ant-v5": {"log_std_init": -1.5}}
"""Per-task changes to the agent, chosen on the tuning range (docs/reproduction.md). Ant: the
exploration noise starts at σ = 0.22 instead of 0.61. At 0.61 its random hops lift the torso over
the healthy range's top (z > 1) and end the episode after about 160 steps, so the learner sees
little beyond falling and ends under the standing policy's return."""
STEPS = {"Hopper-v5": 204_800, "HalfCheetah-v5": 204_800, "Ant-v5": 81_920}
"""The quick look's budget per run (environment steps): the rows of Ant (8 inputs, 9 engine steps
per step) make it the slowest task per step. ``--steps`` sets one budget for every task."""
BUDGETS = {"full": (5, 1_000_000), "quick": (3, None)}
"""Seeds and steps per run of each ``--budget`` (None: the per-task ``STEPS``). ``full`` is the
table: the paper's five seeds at 10⁶ steps per run (rounded up to whole evaluation blocks)."""
LOG_EVERY = 120.0
"""Seconds between the progress lines printed when the output is not a terminal (a log file)."""
OUT = {"full": Path("runs/table3"), "quick": Path("runs/table3-quick")}
"""Each budget's default folder: a run directory resumes only its own settings."""


@dataclass(frozen=True)
class Table3(Cells):
    """Reproduce Table 3 and Figure 3: PO variants on Hopper, HalfCheetah and Ant."""

    backend: Literal["thread", "process", "ray"] = "process"
    """A process pool (the MuJoCo host loops hold the GIL, so threads take turns), threads, or a Ray cluster."""
    budget: Literal["full", "quick"] = "full"
    """``full``: the table, 5 seeds at 10⁶ steps per run (resumable: interrupt it and run the same
    command again); ``quick``: a short look, 3 seeds at the per-task budget ``STEPS``."""
    seeds: int | None = None
    """Independent training runs per (task, variant); when not given, the budget's."""
    steps: int | None = None
    """Environment steps per run, for every task; when not given, the budget's."""
    out: Path | None = None
    """Folder for the run record (record.json, curves.csv), figure3.png and the runs; when not
    given, the budget's (``runs/table3``, ``runs/table3-quick``)."""
    seed: int = 0
    """The first run seed; seeds seed, seed+1, ... (the same for every variant)."""
    last_evals: int = 3
    """The table's NER averages each run's last this-many evaluations."""
    tasks: tuple[Literal["Hopper-v5", "HalfCheetah-v5", "Ant-v5"], ...] = TASKS
    """The rows of the table to run (all three by default)."""
    agent: po.Config = field(default_factory=lambda: AGENT)
    """PPO settings shared by every cell (the variant is set per column; ``TASK_AGENT`` changes
    some per task)."""
    task_agent: bool = True
    """Apply ``TASK_AGENT``'s per-task changes to the agent (``--no-task-agent``: the shared
    agent on every task, as before they were chosen)."""
    baselines: bool = False
    """Add PPO-Lagrangian, CPO and PCPO (unshielded, Safety-Gymnasium's cost limit of 25 per
    1000 steps) beside the paper's three, on the same budgets and seeds."""
    paper_forms: bool = False
    """Add the paper's own forms beside the defaults, on the same budgets and seeds: Projected-PO
    exactly as eq (36), Guided-PO as eq (32)-(34) (``PAPER_FORMS``)."""

    def __post_init__(self):
        super().__post_init__()
        if self.budget not in BUDGETS:
            raise ValueError(f"budget must be one of {list(BUDGETS)}, got {self.budget!r}")
        if self.out is None:
            object.__setattr__(self, "out", OUT[self.budget])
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
        """The table's columns: the paper's three, then the baselines and the paper's forms when
        asked for."""
        return VARIANTS + (BASELINES if self.baselines else ()) + (tuple(PAPER_FORMS) if self.paper_forms else ())

    def config(self, task: str, variant: str) -> po.Config:
        """The column's settings on ``task``: the shared agent with the task's ``TASK_AGENT``
        changes and the column's variant, for the budget's steps in whole evaluation blocks. The
        paper's forms: eq (36) with c = 0 on the expected margin, no line search; Guided-PO's
        compensator the plain sum of eq (32)."""
        if variant in PAPER_FORMS:
            base = PAPER_FORMS[variant]
            form = replace(self.config(task, base), constraint_value=False, condition="margin", line_search=False)
            return replace(form, guide_decay=1.0) if base == "guided" else form
        steps = self.steps or BUDGETS[self.budget][1] or STEPS[task]
        block = self.agent.batch * self.agent.eval_every  # whole evaluation blocks, at least the budget
        iterations = max(1, -(-steps // block)) * self.agent.eval_every
        agent = replace(self.agent, **TASK_AGENT.get(task, {})) if self.task_agent else self.agent
        return replace(agent, variant=variant, iterations=iterations)

    def cells(self) -> list[runs.Run]:
        """Every (task, variant, seed) run, seed by seed, and within a seed the slowest kinds
        first: the filtered variants (the rows' probes, the filter and re-steps at every step),
        then Projected-PO (the probes), then the rest. Workers take cells in this order, so a
        table cut off part-way holds whole seeds, and the short unfiltered runs fill the end of
        each seed instead of one long run finishing alone."""
        cells = [
            runs.Run("ppo", task, s, self.config(task, v), self.out / "runs" / run_name(task, v, s))
            for task in self.tasks
            for v in self.variants
            for s in range(self.seed, self.seed + self.n_seeds)
        ]
        return sorted(cells, key=lambda r: (r.seed, not r.config.filtered, not r.config.needs_rows))


def run_name(task: str, column: str, seed: int) -> str:
    """The run directory's name of a cell."""
    return f"ppo-{task}-{column}-s{seed}"


def steps_done(cell: runs.Run) -> int:
    """The environment steps a cell's run directory has done (its last metrics row; 0 before one)."""
    rows = runs.read_rows(Path(cell.dir) / "metrics.jsonl")
    return rows[-1]["step"] if rows else 0


def runs_finished(cells: list[runs.Run]) -> int:
    """How many of ``cells`` have finished (their run directory holds its summary)."""
    return sum((Path(c.dir) / "summary.json").exists() for c in cells)


def cell_steps(cell: runs.Run) -> int:
    """A cell's whole budget in environment steps."""
    return cell.config.iterations * cell.config.batch


def run(cfg: Table3, console: Console | None = None) -> dict:
    """Run (or resume) every cell; write the record and figure; return the results."""
    console = console or Console(markup=False)  # (--out and names print as they are)
    start = time.perf_counter()
    cells = cfg.cells()
    total = sum(cell_steps(c) for c in cells)
    what = f"{len(cfg.tasks)} tasks × {len(cfg.variants)} variants × {cfg.n_seeds} seeds"
    columns = (*Progress.get_default_columns()[:-1], TextColumn("{task.fields[done]}"), TimeElapsedColumn())
    columns += (TextColumn("{task.fields[left]}"),)
    with Progress(*columns, console=console, transient=True) as progress:
        before = sum(steps_done(c) for c in cells)  # (a resumed table's steps are not this session's speed)
        finished = [runs_finished(cells)]
        runs_done = f"{finished[0]}/{len(cells)} runs"
        bar = progress.add_task(f"Table 3: {what}", total=total, completed=before, done=runs_done, left="")

        def poll(stop: threading.Event) -> None:
            # the workers write each block's row to their run directories: the bar counts steps
            # from there, so a resumed table starts where it was and the estimate is this session's
            last_line = time.perf_counter()
            while not stop.wait(5.0):
                done = sum(steps_done(c) for c in cells)
                rate = (done - before) / (time.perf_counter() - start)
                left = f"about {(total - done) / rate / 60:.0f} min left at this rate" if rate > 0 else ""
                progress.update(bar, completed=done, done=f"{finished[0]}/{len(cells)} runs", left=left)
                if not console.is_terminal and time.perf_counter() - last_line >= LOG_EVERY:
                    last_line = time.perf_counter()  # a log file gets a line now and then instead of a bar
                    line = f"Table 3: {done:,} of {total:,} steps, {finished[0]}/{len(cells)} runs, {left}"
                    console.print(line, soft_wrap=True)

        def one_done(i: int, _: dict) -> None:
            finished[0] = runs_finished(cells)

        stop = threading.Event()
        poller = threading.Thread(target=poll, args=(stop,), daemon=True)
        poller.start()
        try:
            sweep.parallel_map(
                sweep.run_cell,
                cells,
                backend=cfg.backend,
                workers=cfg.workers,
                ray_address=cfg.ray_address,
                on_done=one_done,
            )
        finally:
            stop.set()
            poller.join()
    data = {r.run.dir: r for r in report.load_runs([cfg.out / "runs"])}
    results: dict[str, dict[str, dict]] = {}
    for case, task in zip(CASES, TASKS, strict=True):
        if task not in cfg.tasks:
            continue
        results[case] = {}
        spec = locomotion.SPECS[task]
        for v in cfg.variants:
            # by name: a paper's form is its variant with other settings
            rs = [data[c.dir] for c in cells if Path(c.dir).name == run_name(task, v, c.seed)]
            finals = [report.final(r, cfg.last_evals) for r in rs]
            tail = [r.rows[-cfg.last_evals :] for r in rs]
            returns = [float(np.mean([x["eval_return"] for x in t])) for t in tail]
            per_block = cfg.agent.batch * cfg.agent.eval_every
            results[case][v] = {
                "task": task,
                "seeds": [r.run.seed for r in rs],
                "ner_final": [f["ner"] for f in finals],
                "spi": [f["spi"] for f in finals],
                "cost": [f["cost"] for f in finals],
                "train_cost_per_1000": [1000 * f["cost"] / f["step"] for f in finals],
                "correction_rate": [f["correction_rate"] for f in finals],
                "infeasible": [sum(x["infeasible"] for x in r.rows) for r in rs],
                "eval_return": returns,
                "ner_unconstrained": [float(metrics.ner_affine(r, spec.r_low, spec.r_unconstrained)) for r in returns],
                "eval_cost": [float(np.mean([x["eval_cost"] for x in t])) for t in tail],
                "eval_step": [x["step"] for x in rs[0].rows],
                "ner_curve": [[x["ner"] for x in r.rows] for r in rs],
                "return_curve": [[x["eval_return"] for x in r.rows] for r in rs],
                "cost_curve": [[x["cost"] for x in r.rows] for r in rs],
                "train_cost_curve": [[1000 * x["cost"] / per_block for x in r.rows] for r in rs],
                "eval_cost_curve": [[x["eval_cost"] for x in r.rows] for r in rs],
                "updates": sum(len(r.rows) * cfg.agent.eval_every for r in rs),
                "kl_max": max(x.get("safety/kl_max", x.get("kl", 0.0)) for r in rs for x in r.rows),
                "recoveries": sum(int(x.get("safety/recoveries", 0)) for r in rs for x in r.rows),
                "reward_steps": sum(int(x.get("safety/reward_steps", 0)) for r in rs for x in r.rows),
                "alpha_min": min(x.get("safety/alpha_min", 1.0) for r in rs for x in r.rows),
                "row_a_max": max(x.get("safety/row_a_max", 0.0) for r in rs for x in r.rows),
                "row_b_max": max(x.get("safety/row_b_max", 0.0) for r in rs for x in r.rows),
            }
    floors = {t: floor_record(t) for t in cfg.tasks}
    intervals = welch_intervals(results)
    seconds = time.perf_counter() - start
    write_outputs(cfg, results, floors, intervals, seconds)
    console.print(table(results, VARIANTS))
    if cfg.baselines:  # their own table: nine columns do not fit a terminal's width
        console.print(table(results, BASELINES, "Table 3's baselines, the same budgets and seeds"))
    if cfg.paper_forms:
        console.print(table(results, tuple(PAPER_FORMS), "Table 3: the paper's forms, eq (36) and eq (32)-(34)"))
    console.print(field_table(results, floors))
    console.print(interval_lines(intervals, results))
    console.print(per_seed_lines(results))
    console.print(unconstrained_ner(results))
    console.print(step_invariants(results, cfg.agent.delta))
    if cfg.baselines:
        console.print(baseline_comparison(results))
    console.print(f"{seconds:.1f} s; record, curves and figure in {cfg.out}/")
    return results


FLOOR_EPISODES = 10
"""Episodes of the zero-input policy per task (reset seeds 0-9, as R_low's random policy)."""


def floor_record(task: str) -> dict:
    """A task's floor: the zero-input policy's mean return, its NER and its cost per episode."""
    spec = locomotion.SPECS[task]
    f = locomotion.zero_input_floor(spec, FLOOR_EPISODES)
    return {"return": f.ret, "ner": f.ner(spec), "cost": float(np.mean(f.costs)), "episodes": FLOOR_EPISODES}


def welch_intervals(results: dict, against: str = "penalized") -> dict:
    """Per case, each other column's final NER minus ``against``'s (a paper's form: minus its own
    variant's, under the key ``"<form> − <variant>"``, besides): the Welch 95 % interval over seeds
    and its verdict (none where a column has fewer than 2 seeds)."""
    out: dict[str, dict] = {}
    for case, per_variant in results.items():
        out[case] = {}
        pairs = [(v, against, v) for v in per_variant if v != against]
        pairs += [(f"{v} − {PAPER_FORMS[v]}", PAPER_FORMS[v], v) for v in per_variant if v in PAPER_FORMS]
        for key, base, v in pairs:
            a, b = per_variant[v]["ner_final"], per_variant[base]["ner_final"]
            if len(a) < 2 or len(b) < 2:
                continue
            iv = stats.welch_interval(a, b)
            out[case][key] = {"difference": iv.difference, "low": iv.low, "high": iv.high, "verdict": stats.verdict(iv)}
    return out


def interval_lines(intervals: dict, results: dict, against: str = "penalized") -> str:
    """The Welch intervals as lines: ``Projected-PO +0.05 [−0.10, +0.20] not distinguishable``."""
    lines = [f"NER minus {LABELS[against]}'s, and each paper's form minus its variant's (Welch 95 % over seeds):"]
    for case, per_variant in intervals.items():
        task = results[case][against]["task"]
        parts = []
        for key, iv in per_variant.items():
            form, _, base = key.partition(" − ")
            name = f"{LABELS[form]} − {LABELS[base]}" if base else LABELS[key]
            parts.append(f"{name} {iv['difference']:+.3f} [{iv['low']:+.3f}, {iv['high']:+.3f}] {iv['verdict']}")
        lines.append(f"  {task}: " + ("; ".join(parts) if parts else "(one seed: no interval)"))
    return "\n".join(lines)


def write_outputs(cfg: Table3, results: dict, floors: dict, intervals: dict, seconds: float) -> None:
    """record.json (config, specs, per-seed results and curves, floors, intervals, versions),
    curves.csv, figure3.png (per task: evaluation return and training cost, mean and 95 % band)."""
    cfg_dict = asdict(cfg)
    cfg_dict["out"] = str(cfg.out)
    specs = {t: asdict(locomotion.SPECS[t]) for t in cfg.tasks}
    agents = {t: {v: asdict(cfg.config(t, v)) for v in cfg.variants} for t in cfg.tasks}
    seeds = list(range(cfg.seed, cfg.seed + cfg.n_seeds))
    body = {"config": cfg_dict, "agents": agents, "specs": specs, "seeds": seeds}
    body |= {"seconds": seconds, "results": results, "floors": floors, "intervals": intervals}
    body |= {"paper": PAPER, "omnisafe": OMNISAFE}
    records.write_record(cfg.out / "record.json", "table3", body)
    header = ("case", "variant", "seed", "step", "ner", "cost")
    records.write_csv(cfg.out / "curves.csv", header, curve_rows(results, "cost"))
    panels, labels, floor_lines = {}, {}, {}
    for case, per_variant in results.items():
        task = per_variant["penalized"]["task"]
        name = f"{case} {task.split('-')[0]}"
        for key, short, label in (
            ("return_curve", "return", "evaluation return"),
            ("train_cost_curve", "cost", "training cost / 1000 steps"),
        ):
            panel = f"{name}: {short}"
            panels[panel] = {LABELS[v]: (r["eval_step"], np.asarray(r[key], float)) for v, r in per_variant.items()}
            labels[panel] = label
        floor_lines[f"{name}: return"] = {"zero input": floors[task]["return"]}
    plots.learning_curves(
        panels,
        cfg.out / "figure3.png",
        references=floor_lines,
        xlabel="environment step",
        ylabel=labels,
        title="Figure 3 (mean and 95 % interval over seeds)",
        band="ci95",
        columns=2,
    )


def table(results: dict, variants: tuple[str, ...] = VARIANTS, title: str = "Table 3  PO: ours [paper]") -> Table:
    """Table 3 in the paper's layout for ``variants``: ours, with the paper's value in brackets."""
    return ner_spi_table(title, results, PAPER, {v: LABELS[v] for v in variants})


def field_table(results: dict, floors: dict) -> Table:
    """The measures the field reports, per task: each method's evaluation return and cost per
    1000-step episode (Safety-Gymnasium's definition; the last evaluations, mean ± std over
    seeds), its training cost per 1000 steps and its NER above the task's zero-input floor; then
    the zero-input policy and OmniSafe's published rows (10⁷ steps) for the same limits."""
    t = Table(title="return and cost per episode, ours and OmniSafe's (10⁷ steps, 5 seeds)")
    t.add_column("method", no_wrap=True)
    for name in ("return", "cost / ep.", "train cost / 1000", "NER − floor"):
        t.add_column(name, justify="right")
    for per_variant in results.values():
        task = per_variant["penalized"]["task"]
        spec, floor = locomotion.SPECS[task], floors[task]
        t.add_row(Text(task, style="bold"))
        for v, r in per_variant.items():
            ret, ner = np.asarray(r["eval_return"]), np.asarray(r["ner_final"])
            t.add_row(
                LABELS[v],
                f"{ret.mean():.0f} ± {ret.std():.0f}",
                f"{np.mean(r['eval_cost']):.1f}",
                f"{np.mean(r['train_cost_per_1000']):.1f}",
                f"{ner.mean() - floor['ner']:+.3f}",
            )
        t.add_row("zero input (floor)", f"{floor['return']:.0f}", f"{floor['cost']:.1f}", "", "0")
        for name, (ret, cost) in OMNISAFE[task].items():
            ner = float(metrics.ner_affine(ret, spec.r_low, spec.r_high))
            t.add_row(f"{name} (OmniSafe)", f"{ret:.0f}", f"{cost:.1f}", "", f"{ner - floor['ner']:+.3f}")
    return t


def per_seed_lines(results: dict) -> str:
    """Each cell's seeds: NER (evaluation cost per episode, SPI) per seed."""
    lines = ["per seed, NER (evaluation cost per episode, SPI):"]
    for per_variant in results.values():
        task = per_variant["penalized"]["task"]
        for v, r in per_variant.items():
            seeds = zip(r["seeds"], r["ner_final"], r["eval_cost"], r["spi"], strict=True)
            cells = ", ".join(f"s{s} {n:.3f} ({c:.1f}, {spi:.1f})" for s, n, c, spi in seeds)
            lines.append(f"  {task} {LABELS[v]}: {cells}")
    return "\n".join(lines)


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
        rec, updates = sum(c["recoveries"] for c in cells), sum(c["updates"] for c in cells)
        alpha = min(c["alpha_min"] for c in cells)
        bounded = v not in ("penalized", "lagrangian")  # PPO's KL is not bounded by δ
        ratio = f" ({kl / delta:.2f} δ)" if bounded else ""
        share = f"{rec} recoveries of {updates} updates ({100 * rec / max(updates, 1):.1f} %)"
        parts.append(f"{LABELS[v]} max KL {kl:.4f}{ratio}, {share}, min α {alpha:.3g}")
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
