"""One module per paper table; this file holds what they share."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import jax
import numpy as np
from rich.table import Table

from cbfrl import records, runs
from cbfrl.algos import base

CASES = ("(a)", "(b)", "(c)")
PO_VARIANTS = ("penalized", "projected", "guided")
"""The paper's policy-optimization columns (Tables 3 and 4)."""
BASELINES = ("lagrangian", "cpo", "pcpo")
"""The standard safe-RL baselines that ``--baselines`` adds beside them (same budgets and seeds)."""
TUNING_SEEDS = 1000
"""Seeds from this one up are the tuning range of every table: each default chosen by measurement
was chosen on them (docs/reproduction.md), and no reported table uses them."""
LABELS = {"penalized": "Penalized-PO", "projected": "Projected-PO", "guided": "Guided-PO"}
LABELS |= {"lagrangian": "PPO-Lag", "cpo": "CPO", "pcpo": "PCPO"}
"""Each PO variant's column header."""


@dataclass(frozen=True)
class Cells:
    """Where a table's (case, variant) cells run; each cell vmaps its seeds in one jitted run."""

    backend: Literal["thread", "process", "ray"] = "thread"
    """Threads of this process, a process pool, or a Ray cluster (as in ``cbfrl sweep``)."""
    workers: int = 2
    """Cells run at once (or CPUs of the local Ray cluster)."""
    ray_address: str | None = None
    """An existing Ray cluster for --backend ray; without it a local one is started."""

    def __post_init__(self):
        if self.workers < 1:
            raise ValueError(f"workers must be ≥ 1, got {self.workers}")


def ner_spi_table(title: str, results: dict, paper: dict, columns: dict[str, str]) -> Table:
    """A NER / SPI table in the paper's layout, ours with the paper's value in brackets.

    ``results[case][variant]`` holds ``ner_final`` and ``spi`` per run; ``paper[variant]`` holds
    ``ner`` ((mean, std) per case) and ``spi`` (per case), none for a variant the paper does not
    have (a baseline); ``columns``: variant → column header. Cases missing from ``results`` are
    left out.
    """
    t = Table(title=title)
    t.add_column("Index")
    t.add_column("Case")
    for header in columns.values():
        t.add_column(header, justify="right")
    cases: Sequence[str] = [c for c in CASES if c in results]
    for key in ("ner", "spi"):
        for i, case in enumerate(cases):
            cells = []
            for variant in columns:
                r = results[case][variant]
                ref = paper[variant][key][CASES.index(case)] if variant in paper else None
                if key == "ner":
                    ours = np.asarray(r["ner_final"])
                    theirs = "" if ref is None else f" [{ref[0]:.3f} ± {ref[1]:.3f}]"
                    cells.append(f"{ours.mean():.3f} ± {ours.std():.3f}{theirs}")
                else:
                    cells.append(f"{np.mean(r['spi']):.1f}" + ("" if ref is None else f" [{ref:.1f}]"))
            t.add_row(key.upper() if i == 0 else "", case, *cells)
    return t


def curve_rows(results: dict, column: str) -> list[tuple]:
    """The long-format rows ``(case, variant, seed, step, ner, <column>)`` of every evaluation
    curve: ``results[case][variant]`` holds ``eval_step``, ``ner_curve`` and ``<column>_curve``
    (one curve per seed)."""
    return [
        (case, variant, seed, step, ner, x)
        for case, per_variant in results.items()
        for variant, r in per_variant.items()
        for seed, (ners, xs) in enumerate(zip(r["ner_curve"], r[f"{column}_curve"], strict=True))
        for step, ner, x in zip(r["eval_step"], ners, xs, strict=True)
    ]


def write_runs(out: Path, algo: str, env: str, config: Any, blocks: base.Block, name: str, source: str) -> None:
    """The seeds of one vmapped cell as ordinary run directories, ``out/runs/<name>-s<seed>``:
    ``config.json``, ``metrics.jsonl`` (one :func:`~cbfrl.algos.base.metrics_row` per block, as
    ``cbfrl train`` writes them) and ``summary.json``, so ``cbfrl report`` reads a table's folder
    as it reads a sweep's. ``blocks``: ``[K, E]`` (seeds, blocks) as numpy; ``env``: the task's
    id or the import path of a function building it; ``source``: how the cell ran (its keys are
    the table's, not ``cbfrl train --seed``'s), recorded in both JSON files. The runs are
    finished: ``cbfrl train --resume`` leaves them as they are, and they cannot be extended."""
    n_seeds, n_blocks = np.asarray(blocks.eval.step).shape[:2]
    for k in range(n_seeds):
        d = Path(out) / "runs" / runs.folder_name(f"{name}-s{k}")
        run = runs.Run(algo, env, k, config, d)
        rows = [base.metrics_row(i, jax.tree.map(lambda x, i=i, k=k: x[k, i], blocks)) for i in range(n_blocks)]
        d.mkdir(parents=True, exist_ok=True)
        records.write_atomic(
            d / "config.json", (json.dumps(run.to_json() | {"source": source}, indent=1) + "\n").encode()
        )
        lines = "".join(json.dumps(r, allow_nan=False) + "\n" for r in rows)
        records.write_atomic(d / "metrics.jsonl", lines.encode())
        summary = {"format": "cbfrl.run-summary", "version": runs.VERSION, "blocks": n_blocks, "last": rows[-1]}
        summary["source"] = source
        records.write_atomic(d / "summary.json", (json.dumps(summary, indent=1, allow_nan=False) + "\n").encode())
