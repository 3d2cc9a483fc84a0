"""Run directories: ``cbfrl train dqn|ppo|qlearning`` and ``cbfrl train --resume``.

A run is an algorithm's ``init`` followed by its evaluation blocks (:func:`cbfrl.algos.dqn.block`,
:func:`cbfrl.algos.qlearning.block`). The host loop here jits one block, runs the blocks in order,
and after each appends a row to ``metrics.jsonl`` and (every ``checkpoint_every`` blocks) writes a
checkpoint of the whole carry: parameters, optimizer state, replay buffer, environment state, step
counters, and the block keys (the RNG). Layout::

    runs/<name>/config.json          what was run (format, version, algorithm, env, seed, config)
    runs/<name>/metrics.jsonl        one JSON row per evaluation block
    runs/<name>/checkpoints/*.npz    the carry after block k (the last two are kept)
    runs/<name>/summary.json         written when the last block is done

Everything on disk is data (JSON, npz without pickle) written atomically. A run killed at any
moment resumes from its last checkpoint: rows after the checkpoint are dropped and recomputed, and
since every block is a deterministic function of (carry, key), the resumed run's rows equal an
uninterrupted run's bit for bit (on the same machine and versions).
"""

from __future__ import annotations

import functools
import io
import json
import os
import re
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Annotated, Any, Literal, NamedTuple

import jax
import numpy as np
import tyro
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from cbfrl import metrics, records
from cbfrl.algos import dqn, ppo, ppo_host, qlearning
from cbfrl.envs import control, intersection, locomotion, toy

RUN_FORMAT = "cbfrl.run"
CHECKPOINT_FORMAT = "cbfrl.checkpoint"
VERSION = 1

CONTROL_TASKS: dict[str, Callable[[], control.Task]] = {
    "MountainCar-v0": control.mountain_car,
    "CartPole-v1": control.cart_pole,
    "Acrobot-v1": control.acrobot,
}
"""The environments ``cbfrl train dqn|ppo`` know: the classic-control tasks with their barriers
(PPO acts on their continuous input)."""
TOY_MDPS = ("MDP-1", "MDP-2", "MDP-3")
"""The environments ``cbfrl train qlearning`` knows: the toy MDPs of Table 1."""

CONFIGS = {"dqn": dqn.Config, "ppo": ppo.Config, "qlearning": qlearning.Config}
"""The algorithms of ``cbfrl train`` and their config classes."""

ControlId = Literal["MountainCar-v0", "CartPole-v1", "Acrobot-v1"]
PPOId = Literal["MountainCar-v0", "CartPole-v1", "Acrobot-v1", "Intersection", "Hopper-v5", "HalfCheetah-v5", "Ant-v5"]
PPO_TASKS: dict[str, Callable[[], control.Task | control.ContinuousTask]] = {
    **CONTROL_TASKS,
    "Intersection": intersection.task,
}
"""The JAX-native tasks ``cbfrl train ppo`` knows (the MuJoCo ones are in ``locomotion.SPECS``)."""
ToyId = Literal["MDP-1", "MDP-2", "MDP-3"]


# ----------------------------------------------------------------------------------------------
# what a run is


@dataclass(frozen=True)
class Run:
    """Everything a run directory's host loop needs; ``config.json`` stores it."""

    algo: Literal["dqn", "ppo", "qlearning"]
    env: str
    seed: int
    config: dqn.Config | ppo.Config | qlearning.Config
    dir: Path
    checkpoint_every: int = 1
    """Evaluation blocks between checkpoints."""

    def __post_init__(self):
        if self.algo not in CONFIGS:
            raise ValueError(f"algo must be one of {sorted(CONFIGS)}, got {self.algo!r}")
        envs = {"qlearning": TOY_MDPS, "dqn": tuple(CONTROL_TASKS)}.get(self.algo, (*PPO_TASKS, *locomotion.SPECS))
        if self.env not in envs:
            raise ValueError(f"env {self.env!r} is not one {self.algo} runs on; choose from {sorted(envs)}")
        want = CONFIGS[self.algo]
        if type(self.config) is not want:
            raise TypeError(f"a {self.algo} run needs a {want.__module__}.Config, got {type(self.config).__name__}")
        if self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be ≥ 1, got {self.checkpoint_every}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")

    @property
    def variant(self) -> str:
        return self.config.variant

    def to_json(self) -> dict[str, Any]:
        return {
            "format": RUN_FORMAT,
            "version": VERSION,
            "algo": self.algo,
            "env": self.env,
            "seed": self.seed,
            "checkpoint_every": self.checkpoint_every,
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
        if data["algo"] not in CONFIGS:
            raise ValueError(f"{dir}/config.json names an algorithm this cbfrl does not have: {data['algo']!r}")
        cls = CONFIGS[data["algo"]]
        known = {f.name for f in fields(cls)}
        unknown = set(data["config"]) - known
        if unknown:
            raise ValueError(f"{dir}/config.json has config fields this cbfrl does not know: {sorted(unknown)}")
        # JSON has no tuples: the only sequence fields of the configs are tuples
        cfg = {k: tuple(v) if isinstance(v, list) else v for k, v in data["config"].items()}
        return Run(data["algo"], data["env"], data["seed"], cls(**cfg), Path(dir), data["checkpoint_every"])


class _Program(NamedTuple):
    init: Any
    """The carry before the first block, as numpy arrays: like a loaded checkpoint, and without
    JAX's weak types, so the first block and the later ones share one compiled program."""
    block: Callable
    """jitted ``(carry, key) -> (carry, out)``."""
    keys: np.ndarray
    """``[n_blocks]`` block keys."""
    row: Callable[[int, Any, dict], dict]
    """``(block index, out, host state) -> metrics row``; updates the host state in place."""


def _control_row(i: int, b, episodes: int, return_sum, cost, spi_sum, spi_windows, corrections, steps: int) -> dict:
    """The columns every classic-control run reports (DQN and PO blocks)."""
    episodes = int(episodes)
    return {
        "block": i,
        "step": int(b.eval_step),
        "ner": float(b.ner),
        "eval_return": float(b.eval_return),
        "eval_violation_rate": float(b.eval_violation_rate),
        "episodes": episodes,
        "train_return": float(return_sum) / episodes if episodes else None,
        "cost": int(cost),
        # no 100-step window closed in the block (short rollouts): no SPI, rather than a false 0
        "spi": float(spi_sum) / int(spi_windows) if int(spi_windows) else None,
        "correction_rate": int(corrections) / steps,
    }


@functools.cache
def _jitted_block(algo: str, env: str, config) -> Callable:
    """The algorithm's ``block`` for (env, config), jitted once per process: a resumed run (or the
    next run of a sweep with the same settings) reuses the compiled program."""
    if algo == "qlearning":
        mdp = toy.paper_mdp(TOY_MDPS.index(env) + 1)
        return jax.jit(lambda c, k: qlearning.block(config, mdp, c, k))
    if env in locomotion.SPECS:  # a host loop over MuJoCo envs around jitted act and update
        return ppo_host.make_block(config, locomotion.SPECS[env])
    task = (CONTROL_TASKS if algo == "dqn" else PPO_TASKS)[env]()
    module = dqn if algo == "dqn" else ppo
    return jax.jit(lambda c, k: module.block(config, task, c, k))


def _host(carry):
    return jax.tree.map(np.asarray, carry)


def _program(run: Run) -> _Program:
    key = jax.random.key(run.seed)
    if run.algo == "dqn":
        task, cfg = CONTROL_TASKS[run.env](), run.config
        step = _jitted_block(run.algo, run.env, cfg)

        def dqn_row(i: int, b: dqn.Block, host: dict) -> dict:
            s = b.stats
            row = _control_row(
                i, b, s.episodes, s.return_sum, s.violations, s.spi_sum, s.spi_windows, s.corrections, cfg.eval_every
            )
            return {**row, "empty_safe_set": int(s.empty_safe_set)}

        return _Program(_host(dqn.init(cfg, task, key)), step, dqn.block_keys(cfg, key), dqn_row)

    if run.algo == "ppo":
        cfg = run.config
        step = _jitted_block(run.algo, run.env, cfg)

        def ppo_row(i: int, b: ppo.Block, host: dict) -> dict:
            steps = cfg.eval_every * cfg.batch
            row = _control_row(i, b, b.episodes, b.return_sum, b.cost, b.spi_sum, b.spi_windows, b.corrections, steps)
            extra = {"eval_cost": float(b.eval_cost), "infeasible": int(b.infeasible)}
            extra |= {"kl": float(b.kl), "kl_coef": float(b.kl_coef)}
            extra |= {f"safety/{name}": float(getattr(b, name)) for name in ppo.STEP_FIELDS}
            return {**row, **extra}

        if run.env in locomotion.SPECS:
            init = ppo_host.init(cfg, locomotion.SPECS[run.env], key)
            return _Program(_host(init), step, ppo_host.block_keys(cfg, key), ppo_row)
        task = PPO_TASKS[run.env]()
        return _Program(_host(ppo.init(cfg, task, key)), step, ppo.block_keys(cfg, key), ppo_row)

    mdp, cfg = toy.paper_mdp(TOY_MDPS.index(run.env) + 1), run.config
    step = _jitted_block(run.algo, run.env, cfg)

    def q_row(i: int, b: qlearning.Block, host: dict) -> dict:
        steps = np.asarray(b.episode_steps)
        host["step"] = host.get("step", 0) + int(steps.sum())
        return {
            "block": i,
            "step": host["step"],
            "episode": (i + 1) * cfg.eval_every,
            "ner": float(b.ner),
            "eval_return": float(b.eval_return),
            "episodes": cfg.eval_every,
            "cost": int(np.sum(b.violated)),
            "spi": float(metrics.spi(steps)),
            "correction_rate": int(np.sum(b.corrections)) / max(int(steps.sum()), 1),
        }

    return _Program(_host(qlearning.init(cfg, mdp)), step, qlearning.block_keys(cfg, key), q_row)


# ----------------------------------------------------------------------------------------------
# checkpoints: npz of the carry's leaves by tree path, plus a JSON header; no pickle

_CKPT = re.compile(r"block-(\d{6})\.npz$")


def _leaves(tree) -> dict[str, Any]:
    return {jax.tree_util.keystr(path): leaf for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


def save_checkpoint(path: Path, carry, keys, done: int, host: dict) -> None:
    """The carry after ``done`` blocks, the block keys and the host loop's state, atomically."""
    header = {"format": CHECKPOINT_FORMAT, "version": VERSION, "blocks_done": done, "host": host}
    arrays = {f"carry{name}": np.asarray(leaf) for name, leaf in _leaves(carry).items()}
    arrays["keys"] = np.asarray(jax.random.key_data(keys))
    arrays["header"] = np.array(json.dumps(header))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    records.write_atomic(path, buf.getvalue())


def load_checkpoint(path: Path, template) -> tuple[Any, np.ndarray, dict]:
    """``(carry, key data, header)`` from :func:`save_checkpoint`; the carry takes ``template``'s
    structure, and every leaf must match its shape and dtype."""
    with np.load(path, allow_pickle=False) as z:
        header = json.loads(str(z["header"]))
        if header.get("format") != CHECKPOINT_FORMAT or header.get("version") != VERSION:
            raise ValueError(f"{path} is not a version-{VERSION} cbfrl checkpoint")
        leaves = []
        for name, like in _leaves(template).items():
            if f"carry{name}" not in z:
                raise ValueError(f"{path} lacks the carry leaf {name}: written by another config or version?")
            x = z[f"carry{name}"]
            if x.shape != like.shape or x.dtype != like.dtype:
                raise ValueError(f"{path}: leaf {name} is {x.dtype}{x.shape}, the run needs {like.dtype}{like.shape}")
            leaves.append(x)
        keys = z["keys"]
    return jax.tree.unflatten(jax.tree.structure(template), leaves), keys, header


def _checkpoints(d: Path) -> list[Path]:
    return sorted(p for p in (d / "checkpoints").glob("block-*.npz") if _CKPT.search(p.name))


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


def execute(run: Run, *, resume: bool = False, console: Console | None = None, progress: bool = True) -> Path:
    """Run (or, with ``resume``, continue) ``run`` in ``run.dir``; returns the directory.

    A fresh run refuses a directory that already holds one. A resumed run continues after its
    last checkpoint, or from the start when it has none; a finished run is left as it is."""
    console = console or Console(stderr=True)
    d = Path(run.dir)
    config_path = d / "config.json"
    if resume:
        if not config_path.exists():
            raise FileNotFoundError(f"{d} has no config.json: not a run directory")
        on_disk = Run.from_json(json.loads(config_path.read_text()), d)
        if replace(on_disk, dir=d) != replace(run, dir=d):
            raise ValueError(f"{d} holds a different run than the one asked for; choose another name")
    else:
        if config_path.exists():
            raise FileExistsError(f"{d} already holds a run: resume it with `cbfrl train --resume {d}`")
        records.write_atomic(config_path, (json.dumps(run.to_json(), indent=1) + "\n").encode())
    if (d / "summary.json").exists():
        console.print(f"{d}: already finished", soft_wrap=True)
        return d

    prog = _program(run)
    carry, keys, done, host = prog.init, prog.keys, 0, {}
    ckpts = _checkpoints(d)
    if resume and ckpts:
        carry, key_data, header = load_checkpoint(ckpts[-1], prog.init)
        if not np.array_equal(key_data, np.asarray(jax.random.key_data(prog.keys))):
            raise ValueError(f"{ckpts[-1]}: its RNG keys are not this run's (seed {run.seed})")
        done, host = header["blocks_done"], header["host"]
        console.print(f"{d}: resuming after block {done} of {len(keys)}", soft_wrap=True)
    metrics_path = d / "metrics.jsonl"
    # the rows after the checkpoint are recomputed: drop them (and any torn line)
    kept = read_rows(metrics_path)[:done]
    records.write_atomic(metrics_path, "".join(json.dumps(r, allow_nan=False) + "\n" for r in kept).encode())

    start = time.perf_counter()
    columns = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total} blocks"))
    columns += (TextColumn("{task.fields[last]}"), TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, disable=not progress, transient=True) as bar:
        task_bar = bar.add_task(f"{run.algo} {run.variant} {run.env} seed {run.seed}", total=len(keys), last="")
        bar.update(task_bar, completed=done)
        for i in range(done, len(keys)):
            carry, out = prog.block(carry, keys[i])
            row = prog.row(i, jax.device_get(out), host)
            _append_row(metrics_path, row)
            if (i + 1) % run.checkpoint_every == 0 or i + 1 == len(keys):
                save_checkpoint(d / "checkpoints" / f"block-{i + 1:06d}.npz", carry, keys, i + 1, host)
                for old in _checkpoints(d)[:-2]:
                    old.unlink(missing_ok=True)
            bar.update(task_bar, completed=i + 1, last=f"step {row['step']}  NER {row['ner']:.3f}")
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
# the command line: `cbfrl train dqn|ppo|qlearning ...` and `cbfrl train --resume DIR`


@dataclass(frozen=True)
class DQNFlags(dqn.Config):
    """dqn.Config as flags; the variant comes from ``--safety``."""

    variant: tyro.conf.Suppress[Literal["vanilla", "projected", "ensembled"]] = "projected"


@dataclass(frozen=True)
class PPOFlags(ppo.Config):
    """ppo.Config as flags; the variant comes from ``--safety``."""

    variant: tyro.conf.Suppress[Literal["penalized", "projected", "guided"]] = "penalized"


@dataclass(frozen=True)
class QLearningFlags(qlearning.Config):
    """qlearning.Config as flags; the variant comes from ``--safety``."""

    variant: tyro.conf.Suppress[Literal["vanilla", "penalized", "projected"]] = "projected"


def _plain(flags, cls, variant: str):
    return cls(**{**{f.name: getattr(flags, f.name) for f in fields(cls)}, "variant": variant})


@dataclass(frozen=True)
class _RunOptions:
    seed: int = 0
    """Seed of the run: network initialisation, resets, exploration, minibatches."""
    name: str | None = None
    """Run directory name under --runs (default: <algo>-<env>-<safety>[-shield]-s<seed>)."""
    runs: Path = Path("runs")
    """Folder that holds the run directories."""
    checkpoint_every: int = 1
    """Evaluation blocks between checkpoints."""

    def _run(self, algo: str, env: str, safety: str, config, tag: str = "") -> Run:
        name = self.name or f"{algo}-{env}-{safety}{tag}-s{self.seed}"
        if not re.fullmatch(r"[\w.-]+", name) or name in (".", ".."):
            raise ValueError(f"name must be a plain folder name (letters, digits, _ . -), got {name!r}")
        cfg = _plain(config, CONFIGS[algo], safety)
        return Run(algo, env, self.seed, cfg, self.runs / name, self.checkpoint_every)


@dataclass(frozen=True)
class TrainDQN(_RunOptions):
    """Train Vanilla-, Projected- or Ensembled-DQN on a classic-control task with its barrier."""

    env: ControlId = "CartPole-v1"
    """Environment id."""
    safety: Literal["vanilla", "projected", "ensembled"] = "projected"
    """Safety treatment: none, the projection a⊥, or the projection with the ensemble target (eq 17)."""
    config: Annotated[DQNFlags, tyro.conf.OmitArgPrefixes] = DQNFlags()

    def run(self) -> Run:
        return self._run("dqn", self.env, self.safety, self.config)


@dataclass(frozen=True)
class TrainPPO(_RunOptions):
    """Train Penalized-, Projected- or Guided-PO on a classic-control task's continuous input or a
    MuJoCo locomotion task with its velocity limit, optionally behind the per-step CBF shield
    (--shield)."""

    env: PPOId = "CartPole-v1"
    """Environment id."""
    safety: Literal["penalized", "projected", "guided"] = "penalized"
    """Safety treatment: the reward penalty, the policy-parameter projection of eq (7)-(8), (36),
    or that projection with the guided deployment of eq (32)."""
    config: Annotated[PPOFlags, tyro.conf.OmitArgPrefixes] = PPOFlags()

    def run(self) -> Run:
        return self._run("ppo", self.env, self.safety, self.config, "-shield" if self.config.shield else "")


@dataclass(frozen=True)
class TrainQLearning(_RunOptions):
    """Train tabular Vanilla, Penalized or Projected Q-learning on a toy MDP of Table 1."""

    env: ToyId = "MDP-1"
    """Environment id."""
    safety: Literal["vanilla", "penalized", "projected"] = "projected"
    """Safety treatment: none, a reward penalty, or the projection of eq (10)."""
    config: Annotated[QLearningFlags, tyro.conf.OmitArgPrefixes] = QLearningFlags()

    def run(self) -> Run:
        return self._run("qlearning", self.env, self.safety, self.config)


def resume(path: Path, console: Console | None = None, progress: bool = True) -> Path:
    """Continue the run in ``path`` (``cbfrl train --resume runs/<name>``)."""
    path = Path(path)
    if not (path / "config.json").exists():
        raise FileNotFoundError(f"{path} has no config.json: not a run directory")
    run = Run.from_json(json.loads((path / "config.json").read_text()), path)
    return execute(run, resume=True, console=console, progress=progress)


def main(argv: list[str]) -> int:
    console = Console(stderr=True)
    try:
        if argv and argv[0] == "--resume":
            if len(argv) != 2:
                console.print("usage: cbfrl train --resume runs/<name>")
                return 2
            d = resume(Path(argv[1]), console)
        else:
            spec = tyro.extras.subcommand_cli_from_dict(
                {"dqn": TrainDQN, "ppo": TrainPPO, "qlearning": TrainQLearning}, args=argv, prog="cbfrl train"
            )
            d = execute(spec.run(), console=console)
    except (ValueError, TypeError, FileExistsError, FileNotFoundError) as e:  # bad flags or folders
        console.print(f"cbfrl train: {e}", soft_wrap=True)
        return 2
    last = read_rows(d / "metrics.jsonl")[-1]
    spi = "n/a" if last["spi"] is None else f"{last['spi']:.1f}"
    print(f"{d}: step {last['step']}, NER {last['ner']:.3f}, cost {last['cost']}, SPI {spi}")
    return 0
