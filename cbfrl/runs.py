"""Run directories: a run, its execution and the Python API (``cbfrl.train``); the command line
of ``cbfrl train`` is :mod:`cbfrl.cli`.

A run is a registered algorithm's ``init`` followed by its evaluation blocks
(:class:`cbfrl.algos.base.Algorithm`; each block returns a :class:`cbfrl.algos.base.Block`). The
host loop here builds one block, runs the blocks in order, and after each appends a row to
``metrics.jsonl`` (:func:`row`) and (every ``checkpoint_every`` blocks) writes a
checkpoint of the whole carry: parameters, optimizer state, replay buffer, environment state, step
counters, and the block keys (the RNG). Layout::

    runs/<name>/config.json          what was run (format, version, algorithm, env, seed, config)
    runs/<name>/metrics.jsonl        one JSON row per evaluation block
    runs/<name>/checkpoints/*.npz    the carry after block k (the last two are kept)
    runs/<name>/policy.npz           the deterministic policy of the last checkpoint (cbfrl.policies)
    runs/<name>/summary.json         written when the last block is done

Everything on disk is data (JSON, npz without pickle) written atomically. A run killed at any
moment resumes from its last checkpoint: rows after the checkpoint are dropped and recomputed, and
since every block is a deterministic function of (carry, key), the resumed run's rows equal an
uninterrupted run's bit for bit (on the same machine and versions). An unreadable last
checkpoint (a truncated file) is skipped with a warning for the one before. Ctrl-C stops a run
after its current block, checkpointed, and prints the command that continues it (a second
Ctrl-C stops at once).
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import inspect
import json
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import KW_ONLY, asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from cbfrl import cache, checkpoints, policies, records
from cbfrl.algos import base, dqn_host, ppo_host, qlearning

RUN_FORMAT = "cbfrl.run"
VERSION = 1

ALGORITHMS: dict[str, base.Algorithm] = {
    a.name: a for a in (dqn_host.ALGORITHM, ppo_host.ALGORITHM, qlearning.ALGORITHM)
}
"""The algorithms ``cbfrl train`` and ``cbfrl sweep`` know, by name (:func:`register` adds one)."""


def register(algorithm: base.Algorithm) -> None:
    """Make ``algorithm`` known to run directories, ``cbfrl train``/``sweep`` (in this process:
    a sweep on the process or Ray backend needs the registration in the module its workers
    import) and reports."""
    if not isinstance(algorithm, base.Algorithm):
        raise TypeError(f"register takes a cbfrl.algos.base.Algorithm, got {type(algorithm).__name__}")
    if ALGORITHMS.get(algorithm.name, algorithm) is not algorithm:
        raise ValueError(f"an algorithm named {algorithm.name!r} is already registered")
    ALGORITHMS[algorithm.name] = algorithm


def _algorithm(name: str) -> base.Algorithm:
    if name not in ALGORITHMS:
        raise ValueError(f"algo must be one of {sorted(ALGORITHMS)}, got {name!r}")
    return ALGORITHMS[name]


_IMPORT_PATH = re.compile(r"[A-Za-z_][\w.]*:[A-Za-z_]\w*")


def _check_env(algorithm: base.Algorithm, env: str, spec: str = "") -> None:
    """``env`` names one of the algorithm's tasks or has the shape of an import path; with a
    ``spec``, it may also be any Gymnasium id, and the spec must be an import path."""
    if spec:
        if not _IMPORT_PATH.fullmatch(spec):
            raise ValueError(
                f"spec {spec!r} must be the import path module:name of a SafetySpec (or a function making one)"
            )
        if not env:
            raise ValueError("a spec needs an env: a Gymnasium id or module:function building the env")
        return
    if env not in algorithm.tasks and not _IMPORT_PATH.fullmatch(env):
        raise ValueError(
            f"env {env!r} is not one {algorithm.name} runs on: choose from {sorted(algorithm.tasks)}, "
            "give the import path module:function of a function that builds your task, or a "
            "Gymnasium id with --spec module:name, its safety spec"
        )


def _imported(path: str, what: str) -> Any:
    module, _, name = path.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"{what} {path!r}: cannot import it ({e})") from None


def _takes_no_arguments(fn: Callable) -> bool:
    try:
        inspect.signature(fn).bind()
    except (TypeError, ValueError):
        return False
    return True


def make_task(algorithm: base.Algorithm, env: str, spec: str = "") -> Any:
    """The task of ``env``: one of the algorithm's own ids, or ``"module:function"``, the import
    path of a function of no arguments that builds the task (a user's
    :class:`~cbfrl.envs.base.SafeTask` or :class:`~cbfrl.envs.gym_task.GymTask`; run
    directories store the path, so resuming rebuilds it). With ``spec``, the import path of a
    :class:`~cbfrl.envs.gym_task.SafetySpec` (or of a function of no arguments returning one),
    ``env`` is a Gymnasium environment, a registered id or ``"module:function"`` building it, and
    the task is the :class:`~cbfrl.envs.gym_task.GymTask` of the two."""
    _check_env(algorithm, env, spec)
    if spec:
        from cbfrl.envs.gym_task import GymTask, SafetySpec

        safety = _imported(spec, "spec")
        if callable(safety) and _takes_no_arguments(safety):
            safety = safety()
        if not isinstance(safety, SafetySpec):
            raise ValueError(f"spec {spec!r} is not a cbfrl SafetySpec (it is a {type(safety).__name__})")
        make = _imported(env, "env") if _IMPORT_PATH.fullmatch(env) else env
        if not isinstance(make, str) and not callable(make):
            raise ValueError(f"env {env!r} is not a function (it is a {type(make).__name__})")
        return GymTask(make, safety, name=env)
    if env in algorithm.tasks:
        return algorithm.tasks[env]()
    build = _imported(env, "env")
    if not callable(build):
        raise ValueError(f"env {env!r} is not a function (it is a {type(build).__name__})")
    return build()


def env_id(env: Any, argument: str = "env") -> str:
    """An env (or spec) argument as a run stores it: an id or import path as given; a module-level
    function, or a function or spec (a ``SafetySpec``) bound to a module-level name, as its
    import path. ``argument`` names it in the error."""
    if isinstance(env, str):
        return env
    module, name = getattr(env, "__module__", None), getattr(env, "__qualname__", "")
    if callable(env) and module not in (None, "__main__") and name.isidentifier():
        return f"{module}:{name}"
    # an object bound to a module-level name: a spec (a SafetySpec), or a lambda given a name
    bound = _module_level_name(env) if argument == "spec" or callable(env) else None
    if bound:
        return bound
    if argument == "env" and type(env).__name__ == "SafetySpec":
        raise ValueError(
            f"a SafetySpec is the spec= argument; env is the Gymnasium env it makes a task of, got env={env!r}"
        )
    what = {"env": "an env id, an import path module:function", "spec": "an import path module:name"}[argument]
    kind = "a lambda or a nested function" if callable(env) and not name.isidentifier() else type(env).__name__
    raise ValueError(
        f"{argument} must be {what}, or a module-level function or object of an importable module (a "
        f"run stores how to rebuild its task, and {kind} has no import path; a script's own names are "
        f"__main__'s: give 'script_module:name'), got {env!r}"
    )


def _module_level_name(obj: Any) -> str | None:
    """``module:name`` of the one global of an imported module (not ``__main__``) bound to this
    very object; None when there is none or more than one."""
    found = {
        f"{m}:{k}"
        for m, mod in list(sys.modules.items())
        if m != "__main__" and mod is not None
        for k, v in list(getattr(mod, "__dict__", {}).items())
        if v is obj and k.isidentifier() and not k.startswith("_")
    }
    return found.pop() if len(found) == 1 else None


# ----------------------------------------------------------------------------------------------
# what a run is


_WRITTEN_BEFORE: dict[str, dict[str, Any]] = {
    "dqn": {"ensemble_select": "online"},
    "ppo": {"condition_input": "mean"},
}
"""Config fields whose default differs from what a run recorded before the field existed did:
such a run resumes as it was run (Ensembled-DQN chose a⊥ by the online Q⁰ before
``ensemble_select`` existed; Projected-PO held the condition of the raw mean before
``condition_input``)."""


@dataclass(frozen=True)
class Run:
    """Everything a run directory's host loop needs; ``config.json`` stores it."""

    algo: str
    """A registered algorithm's name (:data:`ALGORITHMS`)."""
    env: str
    seed: int
    config: Any
    """The algorithm's Config."""
    dir: Path
    _: KW_ONLY  # (the rest by name: ten fields are not read right by position)
    checkpoint_every: int = 1
    """Evaluation blocks between checkpoints."""
    extended: tuple[int, ...] = ()
    """The budgets the run had before each extension (:func:`extend`), oldest first."""
    tensorboard: bool = False
    """Also write every row as TensorBoard scalars into ``<dir>/tensorboard`` (the
    ``tensorboard`` extra)."""
    wandb: str = ""
    """Also log every row to this Weights & Biases project (the ``wandb`` extra; off when empty)."""
    spec: str = ""
    """The import path of the safety spec that makes ``env`` (then any Gymnasium environment) a
    task (:func:`make_task`); empty for cbfrl's own tasks and a user's SafeTask or GymTask."""

    def __post_init__(self):
        algorithm = _algorithm(self.algo)
        _check_env(algorithm, self.env, self.spec)
        if type(self.config) is not algorithm.config:
            want = algorithm.config
            raise TypeError(f"a {self.algo} run needs a {want.__module__}.Config, got {type(self.config).__name__}")
        if self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be ≥ 1, got {self.checkpoint_every}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")

    @property
    def algorithm(self) -> base.Algorithm:
        return ALGORITHMS[self.algo]

    @property
    def variant(self) -> str:
        return self.config.variant

    def to_json(self) -> dict[str, Any]:
        return {
            "format": RUN_FORMAT,
            "version": VERSION,
            "algo": self.algo,
            "env": self.env,
            "spec": self.spec,
            "seed": self.seed,
            "checkpoint_every": self.checkpoint_every,
            "extended": list(self.extended),
            "logging": {"tensorboard": self.tensorboard, "wandb": self.wandb},
            "config": asdict(self.config),
            "versions": records.versions(),
        }

    @staticmethod
    def from_json(data: dict[str, Any], dir: Path) -> Run:
        if not isinstance(data, dict) or data.get("format") != RUN_FORMAT:
            raise ValueError(f"{dir}/config.json is not a cbfrl run configuration")
        if data.get("version") != VERSION:
            raise ValueError(f"{dir}/config.json has version {data.get('version')}, this cbfrl reads {VERSION}")
        missing = {"algo", "env", "seed", "checkpoint_every", "config"} - set(data)
        if missing:
            raise ValueError(f"{dir}/config.json lacks {sorted(missing)}")
        if data["algo"] not in ALGORITHMS:
            raise ValueError(f"{dir}/config.json names an algorithm this cbfrl does not have: {data['algo']!r}")
        cls = ALGORITHMS[data["algo"]].config
        known = {f.name for f in fields(cls)}
        unknown = set(data["config"]) - known
        if unknown:
            raise ValueError(f"{dir}/config.json has config fields this cbfrl does not know: {sorted(unknown)}")
        # JSON has no tuples: the only sequence fields of the configs are tuples
        cfg = {k: tuple(v) if isinstance(v, list) else v for k, v in data["config"].items()}
        # a field added with a default other than what its run did before it existed
        cfg = {**_WRITTEN_BEFORE.get(data["algo"], {}), **cfg}
        extended, logging = tuple(data.get("extended", ())), data.get("logging", {})
        return Run(
            data["algo"],
            data["env"],
            data["seed"],
            cls(**cfg),
            Path(dir),
            checkpoint_every=data["checkpoint_every"],
            extended=extended,
            tensorboard=bool(logging.get("tensorboard", False)),
            wandb=str(logging.get("wandb", "")),
            spec=str(data.get("spec", "")),
        )


class _Program(NamedTuple):
    task: Any
    init: Any
    """The carry before the first block, as numpy arrays: like a loaded checkpoint, and without
    JAX's weak types, so the first block and the later ones share one compiled program."""
    block: Callable
    """``(carry, key) -> (carry, Block)``, jitted or a host loop around jitted parts."""
    keys: np.ndarray
    """``[n_blocks]`` block keys."""


def row(i: int, b: base.Block) -> dict:
    """The ``metrics.jsonl`` row of block ``i`` (host values): the same columns for every
    algorithm, and its own ``extra`` as ``safety/<field>``."""
    ev, s = b.eval, b.safety
    episodes, windows = int(s.episodes), int(s.spi_windows)
    out = {
        "block": i,
        "step": int(ev.step),
        "ner": float(ev.ner),
        "eval_return": float(ev.ret),
        "eval_violation_rate": float(ev.violation_rate),
        "eval_cost": float(ev.cost),
        "episodes": episodes,
        "train_return": float(s.return_sum) / episodes if episodes else None,
        "cost": int(s.cost),
        # no window closed in the block (short rollouts): no SPI, rather than a false 0
        "spi": float(s.spi_sum) / windows if windows else None,
        "correction_rate": int(s.corrections) / max(int(s.steps), 1),
        "infeasible": int(s.infeasible),
    }
    out |= {f"safety/{name}": float(v) for name, v in (b.extra._asdict() if b.extra else {}).items()}
    return out | {f"loss/{name}": float(v) for name, v in (b.losses._asdict() if b.losses else {}).items()}


@functools.cache
def _jitted_block(algo: str, env: str, spec: str, config) -> Callable:
    """The algorithm's block for (env, config), built once per process: a resumed run (or the
    next run of a sweep with the same settings) reuses the compiled program."""
    algorithm = ALGORITHMS[algo]
    return algorithm.make_block(config, make_task(algorithm, env, spec))


def _host(carry):
    return jax.tree.map(np.asarray, carry)


def _program(run: Run) -> _Program:
    key, algorithm = jax.random.key(run.seed), run.algorithm
    task = make_task(algorithm, run.env, run.spec)
    init = algorithm.init(run.config, task, key)
    block = _jitted_block(run.algo, run.env, run.spec, run.config)
    return _Program(task, _host(init), block, _block_keys(run, key))


def _block_keys(run: Run, key) -> Any:
    """The run's block keys: the algorithm's for its budget; for an extended run, the keys of its
    first budget, then each extension's new blocks from the run key folded with the extension's
    number (so the blocks already run keep their keys)."""
    algorithm = run.algorithm
    if not run.extended:
        return algorithm.block_keys(run.config, key)
    budgets = (*run.extended, getattr(run.config, algorithm.budget))
    parts, done = [], 0
    for k, budget in enumerate(budgets):
        config = replace(run.config, **{algorithm.budget: budget})
        keys = algorithm.block_keys(config, key if k == 0 else jax.random.fold_in(key, k))
        parts.append(keys[done:])
        done = len(keys)
    return jax.numpy.concatenate(parts)


def _save_policy(run: Run, task: Any, carry, row_: dict) -> None:
    """The run's ``policy.npz``: the deterministic policy of the carry just checkpointed."""
    make = run.algorithm.policy
    if make is None:
        return
    p = make(run.config, task, jax.device_get(carry))
    info = {"algo": run.algo, "env": run.env, "variant": run.variant, "seed": run.seed, "step": row_["step"]}
    policies.save_policy(run.dir / "policy.npz", replace(p, info={**p.info, **info}))


class _Loggers:
    """TensorBoard and W&B beside ``metrics.jsonl``, each opened only when the run asks for it:
    every numeric column of a row is a scalar at the row's env step."""

    def __init__(self, run: Run):
        self.tb = self.wandb = None
        if run.tensorboard:
            try:
                from tensorboardX import SummaryWriter
            except ImportError:
                raise ValueError("--tensorboard needs tensorboardX: pip install 'cbfrl[tensorboard]'") from None
            self.tb = SummaryWriter(str(run.dir / "tensorboard"))
        if run.wandb:
            try:
                import wandb
            except ImportError:
                raise ValueError("--wandb needs the wandb package: pip install 'cbfrl[wandb]'") from None
            # one W&B run per run directory, resumed with it
            run_id = re.sub(r"[^\w-]", "-", run.dir.resolve().name)[:64]
            config = {"algo": run.algo, "env": run.env, "seed": run.seed, **asdict(run.config)}
            self.wandb = wandb.init(project=run.wandb, name=run.dir.name, id=run_id, resume="allow", config=config)

    def log(self, row_: dict, fps: float | None = None) -> None:
        """The row's numeric columns and, where given, the env steps per second of this session
        (``time/fps``: not in ``metrics.jsonl``, which is a function of the seed alone)."""
        scalars = {k: v for k, v in row_.items() if isinstance(v, int | float) and k not in ("block", "step")}
        if fps is not None:
            scalars["time/fps"] = fps
        if self.tb is not None:
            for name, value in scalars.items():
                self.tb.add_scalar(name, value, row_["step"])
            self.tb.flush()
        if self.wandb is not None:
            self.wandb.log(scalars, step=row_["step"])

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()


def _status(row_: dict, steps_per_s: float) -> str:
    """The progress bar's line after a block."""
    spi = "n/a" if row_["spi"] is None else f"{row_['spi']:.1f}"
    ret = f"{row_['eval_return']:.4g}"
    return f"step {row_['step']}  {steps_per_s:,.0f} steps/s  return {ret}  training cost {row_['cost']}  SPI {spi}"


PLAIN_EVERY = 10.0
"""Seconds between the progress lines of a run whose console is not a terminal (a log file)."""


class _PlainProgress:
    """A run's progress as plain lines, for a console that is not a terminal (where a bar prints
    nothing until it ends): a line after every block, and while a block runs (one jitted call or
    a host loop, which report nothing until they return) a line every :data:`PLAIN_EVERY` seconds
    with its time so far against the last block's."""

    def __init__(self, console: Console, name: str, blocks: int, enabled: bool):
        self.console, self.name, self.blocks, self.enabled = console, name, blocks, enabled
        self.block, self.since, self.last_took = 0, time.perf_counter(), None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)

    def __enter__(self):
        if self.enabled:
            self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        return False

    def _print(self, line: str) -> None:
        self.console.print(line, soft_wrap=True, markup=False, highlight=False)

    def block_started(self, i: int) -> None:
        self.block, self.since = i, time.perf_counter()

    def block_done(self, i: int, status: str) -> None:
        self.last_took = time.perf_counter() - self.since
        if self.enabled:
            self._print(f"{self.name}: block {i + 1}/{self.blocks} done in {self.last_took:.0f} s, {status}")

    def _beat(self) -> None:
        while not self._stop.wait(PLAIN_EVERY):
            so_far = time.perf_counter() - self.since
            of = "compiling first" if self.last_took is None else f"the last took {self.last_took:.0f} s"
            self._print(f"{self.name}: block {self.block + 1}/{self.blocks} running for {so_far:.0f} s ({of})")


class Interrupted(Exception):
    """A run stopped by Ctrl-C after its current block was checkpointed."""


class _StopOnInterrupt:
    """While active (in the main thread), the first Ctrl-C asks the run to stop after the current
    block; a second one interrupts at once."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def _handle(self, signum, frame):
        self.requested = True
        signal.signal(signal.SIGINT, self._previous)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc):
        if self._previous is not None and not self.requested:
            signal.signal(signal.SIGINT, self._previous)
        return False


# ----------------------------------------------------------------------------------------------
# the host loop


def read_rows(path: Path) -> list[dict]:
    """The complete rows of a ``metrics.jsonl`` (a torn last line, from a kill mid-write, is dropped)."""
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().split("\n"):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return rows


def _append_row(path: Path, row: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row, allow_nan=False) + "\n")
        f.flush()
        os.fsync(f.fileno())


class RunInUse(ValueError):
    """Another process holds the run directory (it is training it now)."""


@contextlib.contextmanager
def _held(d: Path):
    """Hold run directory ``d`` for this process while the body runs: an exclusive ``flock`` on
    ``d/.lock`` (released when the process ends, however it ends). Two processes running one run
    directory would append the same blocks twice to ``metrics.jsonl``; the second is refused. No
    lock where ``fcntl`` is missing (Windows)."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    d.mkdir(parents=True, exist_ok=True)
    with open(d / ".lock", "a+") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            who = f.read().strip() or "another process"
            raise RunInUse(f"{d} is being run by {who}; wait for it, or stop it first") from None
        f.seek(0)
        f.truncate()
        f.write(f"process {os.getpid()}")
        f.flush()
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def execute(
    run: Run,
    *,
    resume: bool = False,
    console: Console | None = None,
    progress: bool = True,
    callbacks: Sequence[Callable[[dict], bool | None]] = (),
) -> Path:
    """Run (or, with ``resume``, continue) ``run`` in ``run.dir``; returns the directory.

    A fresh run refuses a directory that already holds one. A resumed run continues after its
    last checkpoint, or from the start when it has none; a finished run is left as it is.
    ``callbacks`` are called after every block with its metrics row, in order; one that returns
    False stops the run there, checkpointed and resumable (Stable-Baselines3's rule)."""
    if not all(callable(cb) for cb in callbacks):
        raise TypeError(f"callbacks must be functions of a metrics row, got {list(callbacks)!r}")
    d = Path(run.dir)
    with contextlib.ExitStack() as stack:
        held: list[bool] = []

        def hold() -> None:  # (once: a fresh run's directory is made only once its task is built)
            if not held:
                stack.enter_context(_held(d))
                held.append(True)

        if d.exists():
            hold()
        return _execute(run, resume, console, progress, callbacks, hold)


def _execute(run: Run, resume: bool, console, progress: bool, callbacks, hold: Callable[[], None]) -> Path:
    console = console or Console(stderr=True, markup=False)  # (paths and names print as they are)
    cache.one_thread_schedule()  # (counts only before the process's first computation)
    cache.enable()  # (a sweep's workers and Ray's start here)
    d = Path(run.dir)
    config_path = d / "config.json"
    if resume:
        if not config_path.exists():
            raise FileNotFoundError(f"{d} has no config.json: not a run directory")
        on_disk = Run.from_json(json.loads(config_path.read_text()), d)
        if replace(on_disk, dir=d) != replace(run, dir=d):
            raise ValueError(f"{d} holds a different run than the one asked for; choose another name")
    elif config_path.exists():
        raise FileExistsError(f"{d} already holds a run: resume it with `cbfrl train --resume {d}`")
    if (d / "summary.json").exists():
        console.print(f"{d}: already finished", soft_wrap=True)
        return d

    # the task and the first carry before anything is written: a task the algorithm cannot train
    # on leaves no half-made run directory behind
    prog = _program(run)
    carry, keys, done = prog.init, prog.keys, 0
    loaded = checkpoints.latest(d, prog.init, console) if resume else None
    if loaded is not None:
        carry, key_data, header = loaded
        # (an extended run has more keys than its checkpoints from before: they must lead them)
        ours = np.asarray(jax.random.key_data(prog.keys))
        if not np.array_equal(key_data, ours[: len(key_data)]):
            raise ValueError(f"{d}: the checkpoint's RNG keys are not this run's (seed {run.seed})")
        done = header["blocks_done"]
        console.print(f"{d}: resuming after block {done} of {len(keys)}", soft_wrap=True)
    loggers = _Loggers(run)  # (a logger that is not installed is an error before anything is written)
    hold()
    if not resume:
        records.write_atomic(config_path, (json.dumps(run.to_json(), indent=1) + "\n").encode())
    metrics_path = d / "metrics.jsonl"
    # the rows after the checkpoint are recomputed: drop them (and any torn line)
    kept = read_rows(metrics_path)[:done]
    records.write_atomic(metrics_path, "".join(json.dumps(r, allow_nan=False) + "\n" for r in kept).encode())

    start = time.perf_counter()
    first_step = kept[-1]["step"] if kept else 0
    columns = (TextColumn("{task.description}", markup=False), BarColumn())
    columns += (TextColumn("{task.completed}/{task.total} blocks"), TextColumn("{task.fields[last]}", markup=False))
    columns += (TimeElapsedColumn(), TimeRemainingColumn())
    plain = progress and not console.is_terminal  # (a log file: lines instead of a bar)
    with (
        _StopOnInterrupt() as stop,
        Progress(*columns, console=console, disable=not progress or plain, transient=True) as bar,
        contextlib.closing(loggers),
        _PlainProgress(console, f"{run.algo} {run.variant} {run.env} seed {run.seed}", len(keys), plain) as lines,
    ):
        # the first block of a process compiles its programs before it runs (seconds to a minute)
        task_bar = bar.add_task(
            f"{run.algo} {run.variant} {run.env} seed {run.seed}", total=len(keys), last="compiling…"
        )
        bar.update(task_bar, completed=done)
        for i in range(done, len(keys)):
            lines.block_started(i)
            carry, out = prog.block(carry, keys[i])
            metrics_row = row(i, jax.device_get(out))
            _append_row(metrics_path, metrics_row)
            rate = (metrics_row["step"] - first_step) / max(time.perf_counter() - start, 1e-9)
            loggers.log(metrics_row, fps=rate)
            halt = [cb(dict(metrics_row)) for cb in callbacks].count(False) > 0  # (every one is called)
            if (i + 1) % run.checkpoint_every == 0 or i + 1 == len(keys) or stop.requested or halt:
                checkpoints.save(d / "checkpoints" / f"block-{i + 1:06d}.npz", carry, keys, i + 1)
                _save_policy(run, prog.task, carry, metrics_row)
                for old in checkpoints.listed(d)[:-2]:
                    old.unlink(missing_ok=True)
            bar.update(task_bar, completed=i + 1, last=_status(metrics_row, rate))
            lines.block_done(i, _status(metrics_row, rate))
            if halt and i + 1 < len(keys):
                console.print(f"{d}: stopped by a callback after block {i + 1} of {len(keys)} (checkpointed)")
                return d
            if stop.requested and i + 1 < len(keys):
                raise Interrupted(
                    f"{d}: interrupted after block {i + 1} of {len(keys)} (checkpointed); "
                    f"continue with `cbfrl train --resume {d}`"
                )
    summary = {
        "format": "cbfrl.run-summary",
        "version": VERSION,
        "blocks": len(keys),
        "last": read_rows(metrics_path)[-1],
        "seconds_this_session": time.perf_counter() - start,
    }
    records.write_atomic(d / "summary.json", (json.dumps(summary, indent=1, allow_nan=False) + "\n").encode())
    return d


# ----------------------------------------------------------------------------------------------
# run names and the Python API


def folder_name(name: str) -> str:
    """``name`` if it is a plain folder name (a run directory under ``--runs``), else a ValueError."""
    if not re.fullmatch(r"[\w.-]+", name) or name in (".", ".."):
        raise ValueError(f"name must be a plain folder name (letters, digits, _ . -), got {name!r}")
    return name


def run_name(algorithm: base.Algorithm, env: str, config, seed: int) -> str:
    """The default run directory name: ``<algo>-<env>-<safety>[<tag>]-s<seed>`` (a user's task
    ``module:function`` as ``module.function``)."""
    return f"{algorithm.name}-{env.replace(':', '.')}-{config.variant}{algorithm.tag(config)}-s{seed}"


class Trained(NamedTuple):
    """What :func:`train` returns."""

    dir: Path
    """The run directory (config.json, metrics.jsonl, checkpoints, summary.json)."""
    rows: list[dict]
    """Its ``metrics.jsonl`` rows, one per evaluation block."""

    @property
    def policy(self) -> policies.Policy:
        """The trained deterministic policy (``obs → action``, before the filter), from ``policy.npz``."""
        return policies.load_policy(self.dir)


def train(
    algorithm: str,
    env: str | Callable[[], Any],
    config: Any = None,
    *,
    seed: int = 0,
    runs: Path | str = "runs",
    name: str | None = None,
    checkpoint_every: int = 1,
    resume: bool = False,
    progress: bool = True,
    tensorboard: bool = False,
    wandb: str = "",
    spec: str | Callable[[], Any] | Any = "",
    callbacks: Sequence[Callable[[dict], bool | None]] = (),
) -> Trained:
    """Train a registered algorithm (``"dqn"``, ``"ppo"``, ``"qlearning"``, …) in a run directory,
    as ``cbfrl train`` does.

    ``env``: one of the algorithm's env ids, an import path ``"module:function"``, or a
    module-level function that builds the task (a :class:`~cbfrl.envs.base.SafeTask`: DQN takes
    one with discrete actions and ``violation``, PPO one with a Box input and ``rows``); the run
    stores its import path, so ``cbfrl train --resume`` rebuilds it. ``config``: the algorithm's
    Config (default: its defaults). The directory is ``runs/name`` (default
    ``<algo>-<env>-<safety>-s<seed>``, ``module.function`` for a user's task); with
    ``resume``, a run already there continues after its last checkpoint (a finished one is
    returned as it is) instead of being refused. ``tensorboard``, ``wandb``: also log every row
    as TensorBoard scalars (``<dir>/tensorboard``) or to that W&B project. ``spec``: a
    :class:`~cbfrl.envs.gym_task.SafetySpec` (or a function returning one) of a module, as its
    import path or the object itself (stored as its path), which makes ``env`` any Gymnasium
    environment: a registered id, or a function building it. ``callbacks``: functions called with
    each block's metrics row; one returning False stops the run after that block, checkpointed
    (``resume=True`` continues it)."""
    algo = _algorithm(algorithm)
    env, spec = env_id(env), env_id(spec, "spec") if spec else ""
    config = algo.config() if config is None else config
    name = folder_name(name or run_name(algo, env, config, seed))
    options = dict(checkpoint_every=checkpoint_every, tensorboard=tensorboard, wandb=wandb, spec=spec)
    run = Run(algo.name, env, seed, config, Path(runs) / name, **options)
    d = execute(run, resume=resume and (run.dir / "config.json").exists(), progress=progress, callbacks=callbacks)
    return Trained(d, read_rows(d / "metrics.jsonl"))


def extend(path: Path, budget: int, console: Console | None = None, progress: bool = True) -> Path:
    """Extend the run in ``path`` to ``budget`` (its algorithm's budget field: ``total_steps``,
    ``iterations``, ``episodes``) and continue it (``cbfrl train --resume DIR --total-steps N``).
    The blocks already run are kept; the new ones draw keys of their own (:func:`_block_keys`).
    Schedules that read the budget (DQN's ε) follow the new one from here on."""
    path = Path(path)
    if not (path / "config.json").exists():
        raise FileNotFoundError(f"{path} has no config.json: not a run directory")
    run = Run.from_json(json.loads((path / "config.json").read_text()), path)
    field_ = run.algorithm.budget
    if not field_:
        raise ValueError(f"{run.algo} runs cannot be extended (its algorithm names no budget field)")
    old = getattr(run.config, field_)
    if not (isinstance(budget, int) and budget > old):
        raise ValueError(f"{field_} must be an int above the run's {old} to extend it, got {budget!r}")
    longer = replace(run, config=replace(run.config, **{field_: budget}), extended=(*run.extended, old))
    records.write_atomic(path / "config.json", (json.dumps(longer.to_json(), indent=1) + "\n").encode())
    (path / "summary.json").unlink(missing_ok=True)
    return execute(longer, resume=True, console=console, progress=progress)


def resume(path: Path, console: Console | None = None, progress: bool = True) -> Path:
    """Continue the run in ``path`` (``cbfrl train --resume runs/<name>``)."""
    path = Path(path)
    if not (path / "config.json").exists():
        raise FileNotFoundError(f"{path} has no config.json: not a run directory")
    run = Run.from_json(json.loads((path / "config.json").read_text()), path)
    return execute(run, resume=True, console=console, progress=progress)
