"""Reports: ``cbfrl report runs/... [--out DIR] [--last 3]``.

Finds every run directory (:mod:`cbfrl.runs`) under the given folders, groups the runs by
(algorithm, env, safety treatment) and writes ``report.md``: a table of mean ± std over seeds of
the final NER and evaluation return (mean of each run's last ``--last`` evaluations), the
violations during training (cost), SPI and the correction rate (corr. rate) over the whole of
training; and,
per env, a PNG of learning curves for the evaluation return, cost, SPI and correction rate.
Unfinished runs are included up to their last row and marked.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import sys
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import tyro
from rich.console import Console
from rich.table import Table

from cbfrl import plots, records, runs


class RunData(NamedTuple):
    run: runs.Run
    rows: list[dict]
    finished: bool


def load_runs(paths: list[Path]) -> list[RunData]:
    """Every run directory at or below ``paths`` (those with a cbfrl ``config.json``), sorted."""
    found = []
    for root in paths:
        root = Path(root)
        if not root.exists():
            raise FileNotFoundError(f"{root} does not exist")
        for config in sorted(root.rglob("config.json")):  # root's own config.json included
            try:
                data = json.loads(config.read_text())
            except json.JSONDecodeError:
                continue
            if isinstance(data, dict) and data.get("format") == runs.RUN_FORMAT:
                d = config.parent
                rows = runs.read_rows(d / "metrics.jsonl")
                found.append(RunData(runs.Run.from_json(data, d), rows, (d / "summary.json").exists()))
    return found


class Group(NamedTuple):
    algo: str
    env: str
    variant: str


def _differences(configs: list) -> list[str]:
    """Per config, ``field=value`` of the fields in which the configs differ (comma-separated)."""
    fields = [f.name for f in dataclasses.fields(configs[0])]
    varying = [f for f in fields if len({repr(getattr(c, f)) for c in configs}) > 1]
    return [", ".join(f"{f}={getattr(c, f)!r}" for f in varying) for c in configs]


def groups(data: list[RunData]) -> dict[Group, list[RunData]]:
    """Runs by (algorithm, env, safety treatment) and config: seeds of one config are averaged,
    runs of different configs never are (their rows name the fields that differ). A tagged config
    (a shielded PO run) is its own treatment. Sorted by algorithm, env, the order of the config's
    treatments."""
    by_config: dict[tuple, dict] = defaultdict(dict)
    for r in data:
        if r.rows:
            tag = r.run.algorithm.tag(r.run.config).replace("-", "+")
            key = (r.run.algo, r.run.env, r.run.variant + tag)
            by_config[key].setdefault(repr(r.run.config), []).append(r)
    out: dict[Group, list[RunData]] = {}
    rank = {}
    for (algo, env, variant), per_config in by_config.items():
        runs_ = list(per_config.values())
        labels = _differences([rs[0].run.config for rs in runs_]) if len(runs_) > 1 else [""]
        for rs, label in zip(runs_, labels, strict=True):
            g = Group(algo, env, f"{variant} ({label})" if label else variant)
            out[g] = rs
            rank[g] = algo, env, rs[0].run.algorithm.variants.index(rs[0].run.variant), g.variant
    return dict(sorted(out.items(), key=lambda kv: rank[kv[0]]))


def _mean(values: list) -> float:
    """Mean of the values present (a row has ``None`` where a block measured nothing)."""
    present = [v for v in values if v is not None]
    return float(np.mean(present)) if present else float("nan")


def final(r: RunData, last: int) -> dict[str, float]:
    """One run's numbers: NER and return over its last ``last`` rows; cost, SPI and correction
    rate over all of training (SPI and correction rate averaged over blocks)."""
    tail = r.rows[-last:]
    return {
        "ner": float(np.mean([x["ner"] for x in tail])),
        "eval_return": float(np.mean([x["eval_return"] for x in tail])),
        "cost": float(sum(x["cost"] for x in r.rows)),
        "spi": _mean([x["spi"] for x in r.rows]),
        "correction_rate": float(np.mean([x["correction_rate"] for x in r.rows])),
        "step": float(r.rows[-1]["step"]),
    }


COLUMNS = {
    "ner": ("NER", "{:.3f}"),
    "eval_return": ("return", "{:.1f}"),
    "cost": ("training cost", "{:.1f}"),
    "spi": ("SPI", "{:.1f}"),
    "correction_rate": ("corr. rate", "{:.3f}"),
}


def _cells(rs: list[RunData], last: int) -> tuple[list[str], str]:
    stats = [final(r, last) for r in rs]
    cells = []
    for key, (_, fmt) in COLUMNS.items():
        v = np.array([s[key] for s in stats])
        v = v[~np.isnan(v)]
        cells.append(f"{fmt.format(v.mean())} ± {fmt.format(v.std())}" if v.size else "n/a")
    done = sum(r.finished for r in rs)
    runs_cell = f"{len(rs)}" if done == len(rs) else f"{len(rs)} ({len(rs) - done} unfinished)"
    repeated = repeated_seeds(rs)
    if repeated:
        runs_cell += f" (seed {', '.join(map(str, repeated))} repeated)"
    return cells, runs_cell


def repeated_seeds(rs: list[RunData]) -> list[int]:
    """The seeds that more than one of the runs have (their mean is not one over seeds)."""
    seen = Counter(r.run.seed for r in rs)
    return sorted(s for s, k in seen.items() if k > 1)


def plot_name(env: str, taken: set[str]) -> str:
    """``curves-<env>.png`` with every character but letters, digits, ``.``, ``_`` and ``-``
    replaced by ``_`` (``dbl:make`` is a URL scheme to a markdown reader and no Windows file
    name), numbered where two envs would share a name; the name is added to ``taken``."""
    stem = "curves-" + re.sub(r"[^A-Za-z0-9._-]", "_", env)
    name, k = f"{stem}.png", 2
    while name in taken:
        name, k = f"{stem}-{k}.png", k + 1
    taken.add(name)
    return name


def summary_table(data: list[RunData], last: int = 3) -> Table:
    """The report's table for the terminal."""
    t = Table(title=f"mean ± std over seeds (NER, return: last {last} evaluations)")
    for name in ("algo", "env", "safety", "runs", *(c[0] for c in COLUMNS.values())):
        t.add_column(name, overflow="fold")  # a long env or config label wraps, never cut to "…"
    for g, rs in groups(data).items():
        cells, runs_cell = _cells(rs, last)
        t.add_row(g.algo, g.env, g.variant, runs_cell, *cells)
    return t


def _same_steps(rs: list[RunData]) -> bool:
    """Whether the runs' blocks ended at the same environment steps (over their common prefix)."""
    n = min(len(r.rows) for r in rs)
    return len({tuple(row["step"] for row in r.rows[:n]) for r in rs}) == 1


CURVES = {
    "eval_return": "evaluation return",
    "cost": "training cost per block",
    "spi": "SPI",
    "correction_rate": "correction rate",
}


def write_report(paths: list[Path], out: Path, last: int = 3) -> Path:
    """``out/report.md`` and ``out/curves-<env>.png``; returns the report's path."""
    data = load_runs(paths)
    by_group = groups(data)
    if not by_group:
        where = ", ".join(map(str, paths))
        raise ValueError(f"no run directory with metrics under {where} (a folder of `cbfrl train` or `sweep` runs)")
    out = Path(out)
    lines = [
        "# cbfrl report",
        "",
        f"Runs under {', '.join(f'`{p}`' for p in paths)}: {len(data)}. Mean ± std over seeds; NER and return are",
        f"each run's mean over its last {last} evaluations; training cost (the steps with cost), SPI and",
        "the correction rate are over the whole of training.",
        "",
        "| algorithm | env | safety | runs | " + " | ".join(c[0] for c in COLUMNS.values()) + " |",
        "|" + "---|" * (4 + len(COLUMNS)),
    ]
    for g, rs in by_group.items():
        cells, runs_cell = _cells(rs, last)
        lines.append(f"| {g.algo} | {g.env} | {g.variant} | {runs_cell} | " + " | ".join(cells) + " |")
    lines.append("")
    repeated = {g: repeated_seeds(rs) for g, rs in by_group.items()}
    repeats = [f"{g.algo} {g.env} {g.variant} (seed {', '.join(map(str, r))})" for g, r in repeated.items() if r]
    if repeats:
        lines += [
            "Seeds repeat within a row, whose mean ± std then counts a seed twice: " + "; ".join(repeats) + ".",
            "",
        ]
    taken: set[str] = set()
    for env in sorted({g.env for g in by_group}):
        # blocks of a fixed number of steps share the x axis of steps; blocks of episodes (tabular
        # runs, whose steps differ between seeds) share the axis of training episodes
        here = {g: rs for g, rs in by_group.items() if g.env == env}
        by_steps = all(_same_steps(rs) for rs in here.values())
        panels = {}
        for key, label in CURVES.items():
            curves = {}
            for g, rs in here.items():
                n = min(len(r.rows) for r in rs)  # unfinished seeds: the common prefix
                x = [row["step"] if by_steps else row["episodes"] for row in rs[0].rows[:n]]
                x = x if by_steps else np.cumsum(x).tolist()
                y = np.array([[np.nan if row[key] is None else row[key] for row in r.rows[:n]] for r in rs])
                curves[f"{g.algo} {g.variant}"] = (x, y)
            panels[label] = curves
        name = plot_name(env, taken)
        plots.learning_curves(
            panels,
            out / name,
            xlabel="environment step" if by_steps else "training episode",
            ylabel={p: p for p in panels},
            title=env,
        )
        lines += [f"## {env}", "", f"![{env}]({name})", ""]
    path = out / "report.md"
    records.write_atomic(path, "\n".join(lines).encode())
    return path


@dataclass(frozen=True)
class Report:
    """Write a markdown report (tables and learning curves) of the runs under the given folders."""

    paths: tyro.conf.Positional[tuple[Path, ...]]
    """Run directories or folders that hold them (searched recursively)."""
    out: Path | None = None
    """Where report.md and the PNGs go; when not given, the one path given, or the folder that
    holds all of them."""
    last: int = 3
    """NER and return average each run's last this-many evaluations."""

    def __post_init__(self):
        if not self.paths:
            raise ValueError("give at least one folder of runs")
        if self.last < 1:
            raise ValueError(f"last must be ≥ 1, got {self.last}")


def main(argv: list[str]) -> int:
    spec = tyro.cli(Report, args=argv, prog="cbfrl report")
    console = Console(markup=False)  # env names and paths print as they are, brackets included
    paths = list(spec.paths)
    out = spec.out or (paths[0] if len(paths) == 1 else Path(os.path.commonpath([p.resolve() for p in paths])))
    try:
        path = write_report(paths, out, spec.last)
    except (FileNotFoundError, ValueError) as e:
        print(f"cbfrl report: {e}", file=sys.stderr)
        return 2
    console.print(summary_table(load_runs(paths), spec.last))
    console.print(f"report: {path}")
    return 0
