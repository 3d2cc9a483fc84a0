"""``cbfrl train``'s command line: flags generated from each algorithm's Config (one per field,
its docstring the help), the run options, and ``cbfrl train --resume DIR [--<budget> N]``.

The Python API (:func:`cbfrl.runs.train`) and the run machinery are in :mod:`cbfrl.runs`; this is
only how argv becomes a :class:`~cbfrl.runs.Run`.
"""

from __future__ import annotations

import inspect
import json
import re
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass, make_dataclass
from pathlib import Path
from typing import Annotated, Any, get_args, get_type_hints

import tyro
from rich.console import Console

from cbfrl import algos, monitor, runs
from cbfrl.algos import base


def plain_text(doc: str | None) -> str:
    """A docstring as a help text: Sphinx roles and literals as plain words (``:func:`~a.b.act```
    → ``act``), whitespace collapsed."""
    if not doc:
        return ""
    doc = re.sub(r":\w+:`~?([^`]*?)`", lambda m: m.group(1).rsplit(".", 1)[-1], doc)
    return " ".join(doc.replace("``", "").split())


def field_docs(cls: type) -> dict[str, str]:
    """The docstrings of a dataclass's fields (the string after each annotated field), plain."""
    import ast
    import textwrap

    docs = {}
    for klass in reversed(cls.__mro__):
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, nxt in zip(body, [*body[1:], None], strict=True):
            documented = isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
            documented = documented and isinstance(nxt.value.value, str)
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and documented:
                docs[node.target.id] = plain_text(nxt.value.value)
    return docs


def flags_class(cls: type, special: dict[str, Any] | None = None) -> type:
    """A dataclass ``cls`` as a class of command-line flags: a subclass whose every field has its
    docstring as a plain help text (no Sphinx markup), nested dataclass fields converted the same
    way, and no validation (:func:`from_flags` builds the real one, whose rules then report a bad
    value in one line rather than wrapped by the parser). ``special``: field → its own Annotated
    type."""
    hints, docs, specs = get_type_hints(cls), field_docs(cls), []
    for f in fields(cls):
        kind = hints[f.name]
        factory = f.default_factory
        if special and f.name in special:
            kind = special[f.name]
        elif is_dataclass(kind):
            sub = flags_class(kind)
            make = factory if factory is not MISSING else (lambda d=f.default: d)
            kind = Annotated[sub, tyro.conf.arg(help=docs.get(f.name, ""))]
            factory = lambda s=sub, m=make: _as(m(), s)  # noqa: E731
        else:
            kind = Annotated[kind, tyro.conf.arg(help=docs.get(f.name, ""))]
        default = field(default=f.default) if factory is MISSING else field(default_factory=factory)
        specs.append((f.name, kind, default))
    namespace = {"__post_init__": lambda self: None}
    flags = make_dataclass(f"{cls.__name__}Flags", specs, bases=(cls,), frozen=True, namespace=namespace)
    flags.__doc__ = plain_text(cls.__doc__)
    return flags


def _as(obj: Any, cls: type) -> Any:
    """``obj``'s field values in an instance of ``cls`` (the real class or its flags class),
    nested dataclasses converted too."""
    hints = get_type_hints(cls)
    values = {}
    for f in fields(cls):
        v = getattr(obj, f.name)
        target = hints[f.name]
        target = get_args(target)[0] if get_args(target) and is_dataclass(get_args(target)[0]) else target
        values[f.name] = _as(v, target) if is_dataclass(target) and is_dataclass(v) else v
    return cls(**values)


def from_flags(flags: Any) -> Any:
    """The real (validated) dataclass of a :func:`flags_class` instance."""
    return _as(flags, type(flags).__mro__[1])


def config_flags(algorithm: base.Algorithm, *, with_safety: bool = True) -> type:
    """``algorithm.config`` as flags (:func:`flags_class`): its field ``variant`` is ``--safety``
    (hidden for sweeps, which list the treatments themselves). An instance is a plain config
    (:func:`plain_config`)."""
    arg = tyro.conf.arg(name="safety", help=plain_text(algorithm.variant_help))
    variants = get_type_hints(algorithm.config)["variant"]
    special = {"variant": Annotated[variants, arg if with_safety else tyro.conf.Suppress]}
    return flags_class(algorithm.config, special)


def plain_config(algorithm: base.Algorithm, flags, **changes):
    """The algorithm's own Config with the values of ``flags`` (from :func:`config_flags`)."""
    return algorithm.config(**{f.name: getattr(flags, f.name) for f in fields(algorithm.config)} | changes)


@dataclass(frozen=True)
class _RunOptions:
    seed: int = 0
    """Seed of the run: network initialisation, resets, exploration, minibatches."""
    name: Annotated[
        str | None,
        tyro.conf.arg(metavar="NAME", help_behavior_hint="(default: <algo>-<env>-<safety>[-shield]-s<seed>)"),
    ] = None
    """Run directory name under --runs."""
    runs: Path = Path("runs")
    """Folder that holds the run directories."""
    checkpoint_every: int = 1
    """Evaluation blocks between checkpoints."""
    tensorboard: bool = False
    """Also write TensorBoard event files into the run directory's tensorboard/ (needs tensorboardX:
    the tensorboard extra)."""
    wandb: str = ""
    """Also log to this Weights & Biases project (needs wandb: the wandb extra; off when empty)."""

    def run(self) -> runs.Run:
        algorithm = algos.ALGORITHMS[self.algo]
        config = plain_config(algorithm, self.config)
        name = runs.folder_name(self.name or runs.run_name(algorithm, self.env, config, self.seed))
        d = self.runs / name
        every = self.checkpoint_every
        options = dict(checkpoint_every=every, tensorboard=self.tensorboard, wandb=self.wandb, spec=self.spec)
        return runs.Run(algorithm.name, self.env, self.seed, config, d, **options)


def train_command(algorithm: base.Algorithm) -> type:
    """``cbfrl train <algorithm>``'s flags, a dataclass whose ``run()`` is the :class:`~cbfrl.runs.Run`."""
    flags = config_flags(algorithm)
    ids = ", ".join(algorithm.tasks)
    env_help = (
        f"Environment id ({ids}), or module:function, a function that builds your own task; with "
        "--spec, any Gymnasium env: its id, or module:function building it."
    )
    env = Annotated[str, tyro.conf.arg(help=env_help, metavar="ENV")]
    spec_help = (
        "module:name of the SafetySpec (rows for a Box input, violation for discrete actions) that "
        "makes --env, a Gymnasium environment, a task (cbfrl.envs.gym_task)."
    )
    cls = make_dataclass(
        f"Train{algorithm.name.title()}",
        [
            ("env", env, field(default=algorithm.env)),
            ("spec", Annotated[str, tyro.conf.arg(help=spec_help, metavar="SPEC")], field(default="")),
            ("config", Annotated[flags, tyro.conf.OmitArgPrefixes], field(default_factory=flags)),
        ],
        bases=(_RunOptions,),
        frozen=True,
        namespace={"algo": algorithm.name},
    )
    cls.__doc__ = algorithm.summary
    return cls


def resume_command() -> type:
    """``cbfrl train --resume DIR [--<budget> N]``'s flags: the run directory and one optional
    budget flag per registered algorithm's budget field (``--total-steps``, ``--iterations``,
    ``--episodes``), to extend the run to N."""
    budgets = sorted({a.budget for a in algos.ALGORITHMS.values() if a.budget})
    which = {f: sorted(n for n, a in algos.ALGORITHMS.items() if a.budget == f) for f in budgets}
    fields_ = [("resume", Annotated[Path, tyro.conf.arg(metavar="DIR", help="the run directory (runs/<name>)")])]
    for f in budgets:
        about = tyro.conf.arg(help=f"extend a {' or '.join(which[f])} run to this budget", metavar="N")
        fields_.append((f, Annotated[int | None, about], field(default=None)))
    doc = "Continue a run after its last checkpoint, or with a budget flag extend a finished one."
    return make_dataclass("Resume", fields_, frozen=True, namespace={"__doc__": doc})


def _extension(argv: list[str]) -> tuple[Path, int | None]:
    """``--resume DIR`` → (DIR, None); ``--resume DIR --<budget> N`` → (DIR, N), the flag being
    the run's algorithm's budget field."""
    flags = tyro.cli(resume_command(), args=argv, prog="cbfrl train")
    path, given = flags.resume, {k: v for k, v in asdict(flags).items() if k != "resume" and v is not None}
    if not given:
        return path, None
    if len(given) > 1:
        raise ValueError(f"one budget flag extends a run, got {sorted(given)}")
    if not (path / "config.json").exists():
        raise FileNotFoundError(f"{path} has no config.json: not a run directory")
    run = runs.Run.from_json(json.loads((path / "config.json").read_text()), path)
    (name, budget), own = next(iter(given.items())), run.algorithm.budget
    if name != own:
        flag, want = "--" + name.replace("_", "-"), "--" + own.replace("_", "-")
        raise ValueError(f"a {run.algo} run is extended by {want} N, not {flag}")
    return path, budget


_STEP_BUDGET_FLAGS = ("--total-steps", "--total-timesteps", "--timesteps", "--steps")


def _check_budget_flags(algo: str, flags: list[str]) -> None:
    """A step budget asked of an algorithm that counts its budget otherwise (PPO in iterations,
    Q-learning in episodes) is refused naming that algorithm's own budget flag."""
    budget = algos.ALGORITHMS[algo].budget
    if not budget or budget == "total_steps":
        return
    its_flags = {"--" + f.name.replace("_", "-") for f in fields(algos.ALGORITHMS[algo].config)}
    foreign = set(_STEP_BUDGET_FLAGS) - its_flags
    asked = next((f.split("=")[0] for f in flags if f.split("=")[0] in foreign), None)
    if asked:
        batch = getattr(algos.ALGORITHMS[algo].config(), "batch", None)
        per = f" of n_envs × n_steps environment steps each ({batch} by default)" if batch else ""
        raise ValueError(f"{algo} has no {asked}: its budget is --{budget.replace('_', '-')}{per}")


def _fit_eval_every(algo: str, flags: list[str], console: Console) -> list[str]:
    """A budget below the default evaluation interval, given without ``--eval-every``, evaluates
    once at its end (``--iterations 1`` trains one iteration), said on the console; the flags
    otherwise as given."""
    budget, cfg = algos.ALGORITHMS[algo].budget, algos.ALGORITHMS[algo].config()
    if not budget or not hasattr(cfg, "eval_every"):
        return flags
    name = "--" + budget.replace("_", "-")
    given = {f.split("=")[0]: i for i, f in enumerate(flags)}
    if name not in given or "--eval-every" in given:
        return flags
    i = given[name]
    value = flags[i].split("=", 1)[1] if "=" in flags[i] else (flags[i + 1] if i + 1 < len(flags) else "")
    try:
        n = int(value)
    except ValueError:
        return flags  # (tyro names the bad value)
    if 1 <= n < cfg.eval_every:
        console.print(
            f"cbfrl train: {name} {n} is below the default --eval-every {cfg.eval_every}: evaluating after {n}"
        )
        return [*flags, "--eval-every", str(n)]
    return flags


def main(argv: list[str]) -> int:
    # no rich markup: a message's square brackets ('cbfrl[tensorboard]', a run name 'my[run]',
    # an array [[nan, 1.0]]) are text, not style tags
    console = Console(stderr=True, markup=False)
    try:
        if argv and argv[0] == "--resume":
            path, budget = _extension(argv)
            d = runs.resume(path, console) if budget is None else runs.extend(path, budget, console)
        else:
            commands = {name: train_command(a) for name, a in algos.ALGORITHMS.items()}
            about = (
                "One training run in runs/<name>/, checkpointed after every block. "
                "`cbfrl train --resume runs/<name>` continues a run after its last checkpoint; "
                "`--resume runs/<name> --total-steps N` (DQN; --iterations for PPO, --episodes for "
                "Q-learning) extends it."
            )
            if argv and argv[0] in commands:  # one algorithm's flags: no suggestion from another's
                _check_budget_flags(argv[0], argv[1:])
                flags = _fit_eval_every(argv[0], argv[1:], console)
                spec = tyro.cli(commands[argv[0]], args=flags, prog=f"cbfrl train {argv[0]}")
            else:
                spec = tyro.extras.subcommand_cli_from_dict(commands, args=argv, prog="cbfrl train", description=about)
            d = runs.execute(spec.run(), console=console)
    except (ValueError, TypeError, FileExistsError, FileNotFoundError) as e:  # bad flags or folders
        console.print(f"cbfrl train: {e}", soft_wrap=True)
        return 2
    except monitor.Interrupted as e:
        console.print(f"cbfrl train: {e}", soft_wrap=True)
        return 130
    except KeyboardInterrupt:  # before the blocks began (building the program), or a second Ctrl-C
        console.print("cbfrl train: interrupted; a run that began continues with `cbfrl train --resume <run dir>`")
        return 130
    last = runs.read_rows(d / "metrics.jsonl")[-1]
    spi = "n/a" if last["spi"] is None else f"{last['spi']:.1f}"
    cost = f"training cost {last['cost']} in the last block, evaluation cost {last['eval_cost']:.3g} per episode"
    print(f"{d}: step {last['step']}, NER {last['ner']:.3f}, {cost}, SPI {spi}")
    return 0
