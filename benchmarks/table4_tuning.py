"""Table 4's settings measured on the tuning range (seeds ≥ 1000), never on a reported table.

    python benchmarks/table4_tuning.py [--seed 1000] [--instances 5] [--cases 60]
        COLUMN [COLUMN ...]

Each COLUMN is ``variant[:field=value,...]``, a Table 4 column (penalized, projected, guided, or
one of ``table4.PAPER_FORMS``) with :class:`cbfrl.algos.po.Config` fields changed, e.g.
``projected:constraint_reach=0.5`` or ``guided:guide_decay=1.0,delta=0.1``. Every column trains
its instances at ``--seed``'s keys and drives the same test cases (Table 4's protocol, its
instance and case streams of that seed). Printed per column: success and collisions (% of test
episodes), pass time, the shares of reward steps and recoveries among the updates, and the
largest measured KL per δ, the success per instance; then each column's success against the first
column's, a Welch 95 % interval over instances. docs/reproduction.md lists the runs behind each
default.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import fields, replace

from cbfrl import stats
from cbfrl.experiments import table4


def parse_column(text: str) -> tuple[str, dict]:
    """``variant[:field=value,...]`` → (variant, changed fields), the values typed as the field."""
    variant, _, rest = text.partition(":")
    if variant not in table4.VARIANTS + tuple(table4.PAPER_FORMS):
        raise ValueError(f"unknown column {variant!r}: one of {table4.VARIANTS + tuple(table4.PAPER_FORMS)}")
    types = {f.name: type(getattr(table4.AGENT, f.name)) for f in fields(table4.AGENT)}
    changes = {}
    for item in filter(None, rest.split(",")):
        name, _, value = item.partition("=")
        if name not in types:
            raise ValueError(f"{name!r} is not a po.Config field")
        kind = types[name]
        changes[name] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
    return variant, changes


def measure(cfg: table4.Table4, variant: str, changes: dict) -> dict:
    """One column at ``cfg``'s seed with ``changes`` on its settings."""
    config = replace(cfg.config(variant), **changes)
    learners, blocks = table4.train(cfg, variant, config)
    drives = table4.test_instances(config, learners, table4.case_keys(cfg), table4.test_scenes(cfg, variant))
    r = table4.summarize(drives)
    step = blocks.extra
    updates = config.iterations * cfg.instances
    return r | {
        "reward_steps": 100 * float(step.reward_steps.sum()) / updates,
        "recoveries": 100 * float(step.recoveries.sum()) / updates,
        "kl_max_per_delta": float(step.kl_max.max()) / config.delta,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("columns", nargs="+")
    parser.add_argument("--seed", type=int, default=table4.TUNING_SEEDS)
    parser.add_argument("--instances", type=int, default=5)
    parser.add_argument("--cases", type=int, default=60)
    args = parser.parse_args()
    if args.seed < table4.TUNING_SEEDS:
        parser.error(f"--seed must be in the tuning range (≥ {table4.TUNING_SEEDS}): seeds below it are reported")
    try:
        columns = [(text, *parse_column(text)) for text in args.columns]
    except ValueError as e:
        parser.error(str(e))
    cfg = table4.Table4(seed=args.seed, instances=args.instances, cases=args.cases)
    print(f"seed {args.seed}, {args.instances} instances, {args.cases} cases")
    print(f"{'column':48s} {'success':>8s} {'coll.':>6s} {'time':>6s} {'reward':>7s} {'recov.':>7s} {'KL/δ':>5s}")
    measured = []
    for text, variant, changes in columns:
        t = time.perf_counter()
        r = measure(cfg, variant, changes)
        pass_time = float("nan") if r["pass_time"] is None else r["pass_time"]
        trust_region = variant in ("projected", "guided") or variant in table4.PAPER_FORMS
        steps = (
            f"{r['reward_steps']:6.1f}% {r['recoveries']:6.1f}% {r['kl_max_per_delta']:5.2f}"
            if trust_region
            else f"{'n/a':>7s} {'n/a':>7s} {'n/a':>5s}"  # PPO's epochs: no trust-region step
        )
        per_instance = " / ".join(f"{x:.0f}" for x in r["success_by_instance"])
        print(
            f"{text:48s} {r['success']:7.1f}% {r['collision']:5.1f}% {pass_time:6.2f} {steps}"
            f"  ({time.perf_counter() - t:.0f} s; success per instance {per_instance})",
            flush=True,
        )
        measured.append((text, r["success_by_instance"]))
    if len(measured) > 1 and args.instances > 1:
        first, base = measured[0]
        print(f"success minus {first}'s (points, Welch 95 % over instances):")
        for text, success in measured[1:]:
            iv = stats.welch_interval(success, base)
            print(f"  {text:46s} {iv.difference:+6.1f} [{iv.low:+.1f}, {iv.high:+.1f}] ({stats.verdict(iv)})")


if __name__ == "__main__":
    main()
