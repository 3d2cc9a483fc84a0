"""Run directories: a run, its execution and the Python API (``cbfrl.train``); the command line
of ``cbfrl train`` is :mod:`cbfrl.cli`.

A run is a registered algorithm's ``init`` followed by its evaluation blocks
(:class:`cbfrl.algos.base.Algorithm`; each block returns a :class:`cbfrl.algos.base.Block`). The
host loop here builds one block, runs the blocks in order, and after each appends a row to
``metrics.jsonl`` (:func:`cbfrl.algos.base.metrics_row`) and (every ``checkpoint_every`` blocks) writes a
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
import json
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import KW_ONLY, asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, ProgressColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from cbfrl import algos, cache, checkpoints, monitor, policies, records
from cbfrl.algos import base
from cbfrl.records import append_row, read_rows
from cbfrl.tasks import check_env, env_id, make_task

RUN_FORMAT = "cbfrl.run"
VERSION = 1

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
    """A registered algorithm's name (:data:`cbfrl.algos.ALGORITHMS`)."""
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
        algorithm = algos.algorithm(self.algo)
        check_env(algorithm, self.env, self.spec)
        if type(self.config) is not algorithm.config:
            want = algorithm.config
            raise TypeError(f"a {self.algo} run needs a {want.__module__}.Config, got {type(self.config).__name__}")
        if self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be ≥ 1, got {self.checkpoint_every}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")

    @property
    def algorithm(self) -> base.Algorithm:
        return algos.ALGORITHMS[self.algo]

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
        if data["algo"] not in algos.ALGORITHMS:
            raise ValueError(f"{dir}/config.json names an algorithm this cbfrl does not have: {data['algo']!r}")
        cls = algos.ALGORITHMS[data["algo"]].config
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


@functools.cache
def _jitted_block(algo: str, env: str, spec: str, config) -> Callable:
    """The algorithm's block for (env, config), built once per process: a resumed run (or the
    next run of a sweep with the same settings) reuses the compiled program."""
    algorithm = algos.ALGORITHMS[algo]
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


# ----------------------------------------------------------------------------------------------
# the host loop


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
                stack.enter_context(records.held(d))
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
    loggers = monitor.Loggers(run)  # (a logger that is not installed is an error before anything is written)
    hold()
    if not resume:
        records.write_atomic(config_path, (json.dumps(run.to_json(), indent=1) + "\n").encode())
    metrics_path = d / "metrics.jsonl"
    # the rows after the checkpoint are recomputed: drop them (and any torn line)
    kept = read_rows(metrics_path)[:done]
    records.write_atomic(metrics_path, "".join(json.dumps(r, allow_nan=False) + "\n" for r in kept).encode())

    start = time.perf_counter()
    first_step = kept[-1]["step"] if kept else 0
    columns: list[ProgressColumn] = [TextColumn("{task.description}", markup=False), BarColumn()]
    columns += [TextColumn("{task.completed}/{task.total} blocks"), TextColumn("{task.fields[last]}", markup=False)]
    columns += [TimeElapsedColumn(), TimeRemainingColumn()]
    plain = progress and not console.is_terminal  # (a log file: lines instead of a bar)
    title = f"{run.algo} {run.variant} {run.env} seed {run.seed}"
    with (
        monitor.StopOnInterrupt() as stop,
        Progress(*columns, console=console, disable=not progress or plain, transient=True) as bar,
        contextlib.closing(loggers),
        monitor.PlainProgress(console, title, len(keys), plain) as lines,
    ):
        # the first block of a process compiles its programs before it runs (seconds to a minute)
        task_bar = bar.add_task(title, total=len(keys), last="compiling…")
        bar.update(task_bar, completed=done)
        for i in range(done, len(keys)):
            lines.block_started(i)
            carry, out = prog.block(carry, keys[i])
            metrics_row = base.metrics_row(i, jax.device_get(out))
            append_row(metrics_path, metrics_row)
            rate = (metrics_row["step"] - first_step) / max(time.perf_counter() - start, 1e-9)
            loggers.log(metrics_row, fps=rate)
            halt = [cb(dict(metrics_row)) for cb in callbacks].count(False) > 0  # (every one is called)
            if (i + 1) % run.checkpoint_every == 0 or i + 1 == len(keys) or stop.requested or halt:
                checkpoints.save(d / "checkpoints" / f"block-{i + 1:06d}.npz", carry, keys, i + 1)
                _save_policy(run, prog.task, carry, metrics_row)
                for old in checkpoints.listed(d)[:-2]:
                    old.unlink(missing_ok=True)
            status = monitor.status(metrics_row, rate)
            bar.update(task_bar, completed=i + 1, last=status)
            lines.block_done(i, status)
            if halt and i + 1 < len(keys):
                console.print(f"{d}: stopped by a callback after block {i + 1} of {len(keys)} (checkpointed)")
                return d
            if stop.requested and i + 1 < len(keys):
                raise monitor.Interrupted(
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
    algo = algos.algorithm(algorithm)
    env, spec = env_id(env), env_id(spec, "spec") if spec else ""
    config = algo.config() if config is None else config
    name = folder_name(name or run_name(algo, env, config, seed))
    logging: dict[str, Any] = {"tensorboard": tensorboard, "wandb": wandb}
    run = Run(algo.name, env, seed, config, Path(runs) / name, checkpoint_every=checkpoint_every, spec=spec, **logging)
    d = execute(run, resume=resume and (run.dir / "config.json").exists(), progress=progress, callbacks=callbacks)
    return Trained(d, read_rows(d / "metrics.jsonl"))


def extend(path: Path, budget: int, console: Console | None = None, progress: bool = True) -> Path:
    """Extend the run in ``path`` to ``budget`` (its algorithm's budget field: ``total_steps``,
    ``iterations``, ``episodes``) and continue it (``cbfrl train --resume DIR --total-steps N``).
    The blocks already run are kept; the new ones draw keys of their own (:func:`_block_keys`).
    Schedules that read the budget (DQN's ε) follow the new one from here on."""
    path, data = Path(path), _stored(path)
    if "source" in data:  # a seed of a vmapped table (cbfrl.experiments.write_runs)
        raise ValueError(f"{path} is a run of {data['source']}: its keys are not a `cbfrl train` run's to extend")
    run = Run.from_json(data, path)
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
    run = Run.from_json(_stored(path), Path(path))
    return execute(run, resume=True, console=console, progress=progress)


def _stored(path: Path) -> dict:
    """The ``config.json`` of run directory ``path``."""
    if not (Path(path) / "config.json").exists():
        raise FileNotFoundError(f"{path} has no config.json: not a run directory")
    return json.loads((Path(path) / "config.json").read_text())
