"""Table 3's barrier settings measured on the tuning range (seeds ≥ 1000), never on a reported table.

    python benchmarks/table3_tuning.py [--seed 1000] [--seeds 2] [--steps N] [--out DIR] COLUMN [COLUMN ...]

Each COLUMN is ``task:variant[:key=value,...]``, a Table 3 cell (``Hopper-v5:projected``,
``HalfCheetah-v5:guided:kappa=1.0``, ``Hopper-v5:projected:margin=0.1``,
``HalfCheetah-v5:projected:condition_input=mean``) whose velocity spec
(:class:`cbfrl.envs.locomotion.Spec`) has κ or the rows' margin changed, or whose PPO setting (any
other key: a field of :class:`cbfrl.algos.po.Config`) is changed; everything else is Table 3's
(its agent, its per-task budget unless ``--steps``). Each column runs seeds ``--seed`` … ``--seed + seeds − 1`` as
ordinary, resumable run directories under ``--out``, two at a time. Printed per column: NER mean ±
std over seeds and per seed, SPI (the safe variants are held to ≥ 95), the evaluation cost per
1000-step episode, the largest measured KL per δ and the shares of updates that took the reward step and that were
recoveries.

The changed task is this module's function of that name (``table3_tuning:Hopper_v5__k1p0__m0p05``,
built on demand by the module's ``__getattr__``), so a run directory records how to rebuild it.
"""

from __future__ import annotations

import argparse
import re
import sys
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

from cbfrl import report, runs, sweep
from cbfrl.algos import po
from cbfrl.envs import locomotion
from cbfrl.experiments import TUNING_SEEDS, table3

_NAME = re.compile(r"(?P<task>\w+?_v\d+)__k(?P<kappa>\d+p\d+)__m(?P<margin>\d+p\d+)")


def task_name(task: str, kappa: float, margin: float) -> str:
    """The module-level name of ``task``'s spec with ``kappa`` and ``margin``."""
    number = lambda x: repr(float(x)).replace(".", "p")  # noqa: E731
    return f"{task.replace('-', '_')}__k{number(kappa)}__m{number(margin)}"


def __getattr__(name: str):
    """``Hopper_v5__k1p0__m0p05`` → a function of no arguments building that spec (PEP 562)."""
    m = _NAME.fullmatch(name)
    task = m and m["task"].replace("_", "-")
    if task not in locomotion.SPECS:
        raise AttributeError(name)
    spec = replace(
        locomotion.SPECS[task], kappa=float(m["kappa"].replace("p", ".")), margin=float(m["margin"].replace("p", "."))
    )

    def build() -> locomotion.Spec:
        return spec

    build.__module__, build.__name__, build.__qualname__ = __name__, name, name
    return build


def _setting(key: str, text: str) -> object:
    """A PPO setting's value from its text, by the type of the field's default."""
    default = getattr(po.Config(), key)
    if isinstance(default, bool):
        if text not in ("true", "false"):
            raise ValueError(f"{key} takes true or false, got {text!r}")
        return text == "true"
    return type(default)(text) if isinstance(default, int | float) else text


def parse_column(text: str) -> tuple[str, str, float, float, dict]:
    """``task:variant[:key=value,...]`` → (task, variant, κ, margin, PPO settings), the task's
    own κ and margin by default."""
    task, _, rest = text.partition(":")
    variant, _, changes = rest.partition(":")
    if task not in locomotion.SPECS:
        raise ValueError(f"unknown task {task!r}: one of {list(locomotion.SPECS)}")
    if variant not in table3.VARIANTS:
        raise ValueError(f"unknown variant {variant!r}: one of {list(table3.VARIANTS)}")
    values = {"kappa": locomotion.SPECS[task].kappa, "margin": locomotion.SPECS[task].margin}
    settings, known = {}, {f.name for f in fields(po.Config)} - {"variant", "iterations"}
    for item in filter(None, changes.split(",")):
        key, _, value = item.partition("=")
        if key in values:
            values[key] = float(value)
        elif key in known and not isinstance(getattr(po.Config(), key), tuple):
            settings[key] = _setting(key, value)
        else:
            raise ValueError(f"{key!r} is not kappa, margin or a scalar PPO setting")
    replace(locomotion.SPECS[task], **values)  # the Spec's own checks on κ and the margin
    replace(po.Config(), **settings)  # and the Config's on the settings
    return task, variant, values["kappa"], values["margin"], settings


def _suffix(settings: dict) -> str:
    """The run directories' tag of changed PPO settings ("" when none)."""
    return "".join(f"-{k}={v}" for k, v in sorted(settings.items()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("columns", nargs="+")
    parser.add_argument("--seed", type=int, default=TUNING_SEEDS)
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--steps", type=int, default=None, help="one budget for every task (default: Table 3's)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/table3-tuning"))
    args = parser.parse_args()
    if args.seed < TUNING_SEEDS:
        parser.error(f"--seed must be in the tuning range (≥ {TUNING_SEEDS}): seeds below it are reported")
    if args.seeds < 1:
        parser.error(f"--seeds must be ≥ 1, got {args.seeds}")
    try:
        columns = [(text, *parse_column(text)) for text in args.columns]
    except ValueError as e:
        parser.error(str(e))
    import table3_tuning  # this file under its own name, so the runs' task paths import in any process

    try:
        cfg = table3.Table3(seed=args.seed, seeds=args.seeds, steps=args.steps)
    except ValueError as e:
        parser.error(str(e))
    cells = {
        text: [
            runs.Run(
                "ppo",
                f"table3_tuning:{table3_tuning.task_name(task, kappa, margin)}",
                s,
                replace(cfg.config(task, variant), **settings),
                args.out / f"{table3_tuning.task_name(task, kappa, margin)}-{variant}{_suffix(settings)}-s{s}",
            )
            for s in range(args.seed, args.seed + args.seeds)
        ]
        for text, task, variant, kappa, margin, settings in columns
    }
    todo = [c for cs in cells.values() for c in cs]
    print(f"{len(todo)} runs, seeds {args.seed}-{args.seed + args.seeds - 1}, under {args.out}", flush=True)
    sweep.parallel_map(
        sweep.run_cell,
        todo,
        workers=args.workers,
        on_done=lambda i, _: print(f"  done {todo[i].dir}", flush=True),
    )
    data = {r.run.dir: r for r in report.load_runs([args.out])}
    print(
        f"{'column':44s} {'NER':>15s} {'per seed':>22s} {'SPI':>6s} {'cost':>6s} {'KL/δ':>5s}"
        f" {'reward':>7s} {'recov.':>7s}"
    )
    for text, cs in cells.items():
        rs = [data[c.dir] for c in cs]
        finals = [report.final(r, cfg.last_evals) for r in rs]
        ner = np.array([f["ner"] for f in finals])
        spi = np.mean([f["spi"] for f in finals])
        cost = np.mean([np.mean([x["eval_cost"] for x in r.rows[-cfg.last_evals :]]) for r in rs])
        delta = cs[0].config.delta
        kl = max(x.get("safety/kl_max", 0.0) for r in rs for x in r.rows) / delta
        updates = sum(len(r.rows) * cs[0].config.eval_every for r in rs)
        recoveries = sum(int(x.get("safety/recoveries", 0)) for r in rs for x in r.rows)
        reward_steps = sum(int(x.get("safety/reward_steps", 0)) for r in rs for x in r.rows)
        per_seed = " / ".join(f"{x:.3f}" for x in ner)
        print(
            f"{text:44s} {ner.mean():.3f} ± {ner.std(ddof=1) if len(ner) > 1 else 0.0:.3f} {per_seed:>22s} "
            f"{spi:6.1f} {cost:6.1f} {kl:5.2f} {100 * reward_steps / updates:6.1f}% {100 * recoveries / updates:6.1f}%",
            flush=True,
        )


if __name__ == "__main__":
    sys.exit(main())
