"""Command line: ``cbfrl reproduce|train|sweep|report|eval ...`` (also ``python -m cbfrl``)."""

from __future__ import annotations

import os
import sys

import tyro

USAGE = """usage: cbfrl COMMAND ...

commands:
  reproduce TABLE   run one of the paper's experiments and print ours beside the paper's numbers
                    (tables: table1, table2, table3, table4)
  train ALGO        one training run in runs/<name>/ (algorithms: dqn, ppo, qlearning); checkpointed
  train --resume D  continue the run in folder D after its last checkpoint
  sweep ALGO        runs over envs × safety modes × seeds, on a process pool or a Ray cluster
  report DIR...     a markdown report with tables and learning curves of the runs under DIR
  eval RUN          run a trained policy (RUN/policy.npz) on its task: return, cost, SPI, the
                    filter's corrections; --video out.gif|out.mp4 draws an episode

  cbfrl reproduce table1 --help, cbfrl train dqn --help, ...   for the options of one command

Compiled programs are kept in a cache under the user's cache folder (cbfrl/xla/), so a second
run of the same settings starts at once; `cbfrl --no-compilation-cache COMMAND ...` or
CBFRL_COMPILATION_CACHE=off does without it, CBFRL_COMPILATION_CACHE=DIR puts it in DIR.
"""


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--no-compilation-cache"]:
        argv = argv[1:]
        os.environ["CBFRL_COMPILATION_CACHE"] = "off"  # (cache.ENV, for a sweep's workers too)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0
    from cbfrl import cache

    cache.one_thread_schedule()  # before the first computation, which starts XLA
    cache.enable()
    command, rest = argv[0], argv[1:]
    if command == "reproduce":
        return _reproduce(rest)
    if command == "train":
        from cbfrl import cli

        return cli.main(rest)
    if command == "sweep":
        from cbfrl import sweep

        return sweep.main(rest)
    if command == "report":
        from cbfrl import report

        return report.main(rest)
    if command == "eval":
        from cbfrl import evaluate

        return evaluate.main(rest)
    print(f"cbfrl: unknown command {command!r}\n\n{USAGE}", file=sys.stderr)
    return 2


TABLES = ("table1", "table2", "table3", "table4")


def _reproduce(rest: list[str]) -> int:
    """``cbfrl reproduce TABLE ...``: only the named table's module is imported and its flags
    parsed (the four tables' flags take the parser about a second)."""
    import importlib

    from cbfrl.cli import flags_class, from_flags

    def table(name: str) -> tuple:  # its module and flags class
        module = importlib.import_module(f"cbfrl.experiments.{name}")
        return module, flags_class(getattr(module, name.capitalize()))

    if not (rest[:1] and rest[0] in TABLES):  # help, or no table: the four tables' parser says so
        every = {name: table(name)[1] for name in TABLES}
        tyro.extras.subcommand_cli_from_dict(every, args=rest, prog="cbfrl reproduce")
        return 2  # (it exits: a table named first takes the branch below)
    module, cls = table(rest[0])
    flags = tyro.cli(cls, args=rest[1:], prog=f"cbfrl reproduce {rest[0]}")
    try:
        cfg = from_flags(flags)
    except ValueError as e:  # a config rule, in one line
        print(f"cbfrl reproduce: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    module.main(cfg)
    return 0


if __name__ == "__main__":
    sys.exit(main())
