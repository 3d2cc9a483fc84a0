"""Sweeps: ``cbfrl sweep <algorithm>`` over envs × safety modes × seeds.

Every cell is an ordinary run directory (:mod:`cbfrl.runs`) under ``--out``, so a sweep that is
interrupted and started again resumes each unfinished run from its checkpoint and skips the
finished ones. The cells run on a local process pool (default), or with ``--backend ray`` on a Ray
cluster (``pip install 'cbfrl[ray]'``): a local one started for the sweep, or an existing one given
by ``--ray-address``, whose nodes must have cbfrl installed and see ``--out`` (a shared disk).
Each cell is a deterministic function of its run, so every backend gives the same rows.
"""

from __future__ import annotations

import functools
import json
import multiprocessing
import os
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field, make_dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import tyro
from rich.console import Console
from rich.progress import Progress

from cbfrl import algos, cli, records, runs
from cbfrl.algos import base
from cbfrl.cache import usable_cpus
from cbfrl.envs import locomotion

Backend = Literal["process", "ray", "thread"]
T = TypeVar("T")
R = TypeVar("R")


def parallel_map(
    fn: Callable[[T], R],
    items: Sequence[T],
    *,
    backend: Backend = "process",
    workers: int = 2,
    ray_address: str | None = None,
    on_done: Callable[[int, R], None] | None = None,
) -> list[R]:
    """``[fn(x) for x in items]`` in parallel, in the order of ``items``; ``on_done(i, result)``
    is called as each finishes. ``fn`` must be a module-level function for the process and Ray
    backends (it is pickled by reference). Processes start by ``spawn``: JAX is not fork-safe."""
    if backend not in ("process", "ray", "thread"):
        raise ValueError(f"backend must be process, ray or thread, got {backend!r}")
    if workers < 1:
        raise ValueError(f"workers must be ≥ 1, got {workers}")
    if backend == "ray":
        return _ray_map(fn, items, workers, ray_address, on_done)
    if backend == "process":
        fn = functools.partial(_with_engine_threads, fn, _engine_share(workers, ray=False))
    results: list[Any] = [None] * len(items)
    pool: Executor
    if backend == "thread":
        pool = ThreadPoolExecutor(workers)
    else:
        pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    with pool:
        futures = {pool.submit(fn, x): i for i, x in enumerate(items)}
        for future in as_completed(futures):
            i = futures[future]
            results[i] = future.result()
            if on_done:
                on_done(i, results[i])
    return results


def _engine_share(workers: int, ray: bool) -> str | None:
    """Threads for each worker's MuJoCo engine (``CBFRL_MUJOCO_THREADS``) where the user has not
    set it and the default would oversubscribe: this machine's CPUs shared among the local workers,
    one for a Ray task (it holds one CPU). Workers side by side, each stepping in every CPU, would
    only contend. None: the default."""
    if locomotion.THREADS_ENV in os.environ:
        return os.environ[locomotion.THREADS_ENV]
    if ray:
        return "1"
    cpus = usable_cpus()
    return str(max(1, cpus // workers)) if cpus // workers < 2 else None


def _with_engine_threads(fn: Callable[[T], R], threads: str | None, x: T) -> R:
    if threads is not None:
        os.environ[locomotion.THREADS_ENV] = threads
    return fn(x)


def _ray_map(fn, items, workers: int, address: str | None, on_done) -> list:
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError as e:
        raise ImportError("--backend ray needs Ray: pip install 'cbfrl[ray]'") from e
    started = not ray.is_initialized()
    if started and address:
        ray.init(address=address, log_to_driver=False)
    elif started:
        # a private local cluster on the loopback interface, without the dashboard
        ray.init(_node_ip_address="127.0.0.1", include_dashboard=False, num_cpus=workers, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1)(_with_engine_threads)
        threads = _engine_share(workers, ray=True)
        refs = [remote.remote(fn, threads, x) for x in items]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list[Any] = [None] * len(items)
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            i = index[ready[0]]
            results[i] = ray.get(ready[0])
            if on_done:
                on_done(i, results[i])
        return results
    finally:
        if started:
            ray.shutdown()


def run_cell(run: runs.Run) -> dict:
    """One sweep cell: the run, resumed when its directory already holds it; its last row."""
    d = runs.execute(run, resume=(Path(run.dir) / "config.json").exists(), progress=False)
    return runs.read_rows(d / "metrics.jsonl")[-1]


@dataclass(frozen=True)
class _Common:
    seeds: tuple[int, ...] = (0, 1, 2)
    """One run per seed in every (env, safety) cell."""
    out: Path = Path("runs/sweep")
    """Folder of the sweep's run directories (<algo>-<env>-<safety>-s<seed>)."""
    backend: Backend = "process"
    """A local process pool, a Ray cluster, or threads (for algorithms registered only in this
    process)."""
    workers: int = 2
    """Processes of the pool, or CPUs of the local Ray cluster started for the sweep."""
    ray_address: str | None = None
    """An existing Ray cluster (e.g. 10.0.0.5:6379 or auto); without it a local one is started."""
    checkpoint_every: int = 1
    """Evaluation blocks between checkpoints of each run."""
    spec: str = ""
    """module:name of a SafetySpec that makes every env of --envs, then Gymnasium environments, a
    task (as cbfrl train's --spec)."""

    def cells(self) -> list[runs.Run]:
        """One run per (env, safety treatment, seed), named as ``cbfrl train`` names it."""
        algorithm = algos.ALGORITHMS[self.algo]
        cells = []
        for env in self.envs:
            for variant in self.safety:
                config = cli.plain_config(algorithm, self.config, variant=variant)
                for seed in self.seeds:
                    d = self.out / runs.run_name(algorithm, env, config, seed)
                    run = runs.Run(
                        algorithm.name, env, seed, config, d, checkpoint_every=self.checkpoint_every, spec=self.spec
                    )
                    cells.append(run)
        return cells


def sweep_command(algorithm: base.Algorithm) -> type:
    """``cbfrl sweep <algorithm>``'s flags: envs × safety treatments × seeds."""
    flags = cli.config_flags(algorithm, with_safety=False)
    variants = algorithm.variants
    ids = ", ".join(algorithm.tasks)
    env_help = tyro.conf.arg(help=f"Environment ids ({ids}), or module:function paths of your own tasks.")
    help_safety = tyro.conf.arg(help=f"Safety treatments (see cbfrl train {algorithm.name} --help).")
    cls = make_dataclass(
        f"Sweep{algorithm.name.title()}",
        [
            ("envs", Annotated[tuple[str, ...], env_help], field(default=(algorithm.env,))),
            ("safety", Annotated[tuple[Literal[variants], ...], help_safety], field(default=variants)),
            ("config", Annotated[flags, tyro.conf.OmitArgPrefixes], field(default_factory=flags)),
        ],
        bases=(_Common,),
        frozen=True,
        namespace={"algo": algorithm.name},
    )
    cls.__doc__ = f"{algorithm.name} over envs × safety treatments × seeds."
    return cls


def sweep(spec: _Common, console: Console | None = None) -> list[dict]:
    """Run every cell of ``spec``; write ``sweep.json`` (the cells and their last rows) in ``out``."""
    console = console or Console(stderr=True, markup=False)
    cells = spec.cells()
    if not cells:
        raise ValueError("the sweep is empty: give at least one env, safety mode and seed")
    if len({c.dir for c in cells}) != len(cells):
        raise ValueError("the sweep lists a cell twice (repeated env, safety mode or seed)")
    with Progress(console=console, transient=True) as progress:
        bar = progress.add_task(f"sweep: {len(cells)} runs on {spec.backend}", total=len(cells))
        last = parallel_map(
            run_cell,
            cells,
            backend=spec.backend,
            workers=spec.workers,
            ray_address=spec.ray_address,
            on_done=lambda i, _: progress.advance(bar),
        )
    body = {
        "format": "cbfrl.sweep",
        "version": runs.VERSION,
        "backend": spec.backend,
        "runs": [{"dir": str(c.dir.relative_to(spec.out)), "last": row} for c, row in zip(cells, last, strict=True)],
    }
    records.write_atomic(spec.out / "sweep.json", (json.dumps(body, indent=1, allow_nan=False) + "\n").encode())
    return last


def main(argv: list[str]) -> int:
    from cbfrl import report

    commands = {name: sweep_command(a) for name, a in algos.ALGORITHMS.items()}
    spec = tyro.extras.subcommand_cli_from_dict(commands, args=argv, prog="cbfrl sweep")
    console = Console(markup=False)  # (env names and paths print as they are)
    try:
        spec.cells()  # every run's config, validated before any starts
    except (ValueError, TypeError) as e:
        print(f"cbfrl sweep: {e}", file=sys.stderr)
        return 2
    sweep(spec, console)
    console.print(report.summary_table(report.load_runs([spec.out])))
    console.print(f"runs in {spec.out}/; `cbfrl report {spec.out}` writes the report with learning curves")
    return 0
