"""``cbfrl eval``: a trained policy (``policy.npz``) on its run's task, or on another.

:func:`evaluate` runs the policy of a run directory on the run's own task, with the filter the run
deploys (``--filter``: the projection of a discrete action onto the safe set a⊥, or of the input
onto the CBF rows, as in training, with the run's refinement and margin) or without it, and
reports return, cost, SPI, the filter's correction rate and its infeasible steps; with ``video``
it writes the first episode as a GIF (Pillow) or MP4 (the ``video`` extra: imageio with ffmpeg).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from cbfrl.metrics import correction_rate
from cbfrl.policies import Policy, load_policy


@dataclass(frozen=True)
class Evaluation:
    """What :func:`evaluate` measured, per episode and in total."""

    returns: list[float]
    costs: list[float]
    """Steps with cost, per episode."""
    steps: int
    spi: float | None
    corrections: int
    """Steps on which the filter changed the (clipped) action."""
    infeasible: int
    """Steps on which the safe set was empty (the least-violation action was taken)."""
    filtered: bool
    video: Path | None = None

    def line(self) -> str:
        r, c = np.asarray(self.returns), np.asarray(self.costs)
        spi = "n/a" if self.spi is None else f"{self.spi:.1f}"
        return (
            f"{len(r)} episodes {'with' if self.filtered else 'without'} the filter: return {r.mean():.3f} ± "
            f"{r.std():.3f}, cost {c.mean():.2f} per episode, SPI {spi}, correction rate "
            f"{correction_rate(self.corrections, self.steps, xp=np):.3f}, infeasible steps {self.infeasible}"
        )


def evaluate(
    run: Path | str,
    *,
    episodes: int = 10,
    filter: bool | None = None,
    video: Path | str | None = None,
    seed: int = 0,
    env: str | Callable[[], Any] | None = None,
    spec: str | Callable[[], Any] | Any = None,
    refine: int | None = None,
    margin: float | None = None,
) -> Evaluation:
    """Run the policy of run directory ``run`` on the run's own task for ``episodes`` episodes
    (reset seeds from ``seed``): with the run's filter (``filter=None``: as the run deploys it),
    and optionally a video of the first episode (``.gif`` or ``.mp4``).

    ``env``, ``spec``: evaluate on another task than the run's, given as ``cbfrl train`` takes it
    (an env id of the run's algorithm or ``module:function``; with ``spec``, a SafetySpec that
    makes it a Gymnasium env's task); ``spec`` alone keeps the run's env with another spec. The
    task must give observations of the policy's size and take its kind of action; its filter is
    the one of that task's spec. ``refine``, ``margin``: the filter's re-linearisations and the
    tightening of its rows (in units of h), as the run trained with (``policy.npz``) unless given."""
    from cbfrl import runs
    from cbfrl.envs.base import Discrete, HostTask, SafeTask
    from cbfrl.envs.toy import ToyMDP
    from cbfrl.envs.toy import task as toy_task

    if not (isinstance(episodes, int) and episodes >= 1):
        raise ValueError(f"episodes must be an int ≥ 1, got {episodes!r}")
    if video is not None and Path(video).suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"video must end in .gif or .mp4, got {str(video)!r}")
    run = Path(run)
    if not (run / "config.json").exists():
        raise FileNotFoundError(f"{run} is not a run directory (no config.json): evaluate needs the run's task")
    if refine is not None and not (isinstance(refine, int) and refine >= 0):
        raise ValueError(f"refine must be an int ≥ 0, got {refine!r}")
    if margin is not None and not (isinstance(margin, int | float) and np.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be a finite number ≥ 0, got {margin!r}")
    policy = load_policy(run)
    told = {k: v for k, v in (("refine", refine), ("margin", margin)) if v is not None}
    if told:
        policy = replace(policy, info={**policy.info, **told})
    trained = runs.Run.from_json(json.loads((run / "config.json").read_text()), run)
    env_name = trained.env if env is None else runs.env_id(env)
    spec_name = (trained.spec if env is None else "") if spec is None else runs.env_id(spec, "spec")
    try:
        task = runs.make_task(trained.algorithm, env_name, spec_name)
    except (ValueError, TypeError) as e:
        if env is None and spec is None:
            raise
        given = f"env {env_name!r}" + (f" with spec {spec_name!r}" if spec_name else "")
        raise ValueError(f"cannot evaluate on {given}: {e}") from None
    task = toy_task(task) if isinstance(task, ToyMDP) else task
    if video is not None and isinstance(task, SafeTask) and task.render is None:
        raise ValueError(f"task {env_name!r} cannot be drawn (its SafeTask has no render function)")
    filtered = bool(policy.info.get("filter", False)) if filter is None else bool(filter)
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, 2**31 - 1, size=episodes)
    if isinstance(task, SafeTask):
        discrete = isinstance(task.actions, Discrete)
        _check_fits(policy, env_name, task.obs_dim, discrete, task.n_actions if discrete else task.act_dim)
        episode = _safe_task_episodes(task, policy, filtered)
    elif isinstance(task, HostTask):
        episode = _host_task_episodes(task, policy, filtered, video is not None, env_name)
    elif hasattr(task, "step") and hasattr(task, "action_space"):  # a Gymnasium env without its spec
        raise ValueError(f"env {env_name!r} builds a Gymnasium env: give its SafetySpec too (spec=, --spec)")
    else:
        raise TypeError(f"cannot evaluate on a {type(task).__name__}")
    results = [episode(int(s), video is not None and k == 0) for k, s in enumerate(seeds)]
    if video is not None:
        write_video(Path(video), results[0].frames)
    windows = [w for r in results for w in r.windows]
    return Evaluation(
        returns=[r.ret for r in results],
        costs=[r.cost for r in results],
        steps=sum(r.steps for r in results),
        spi=float(np.mean(windows)) if windows else None,
        corrections=sum(r.corrections for r in results),
        infeasible=sum(r.infeasible for r in results),
        filtered=filtered,
        video=None if video is None else Path(video),
    )


@dataclass
class _Episode:
    ret: float = 0.0
    cost: float = 0.0
    steps: int = 0
    corrections: int = 0
    infeasible: int = 0
    windows: list[int] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)
    _first: int = 0

    def record(self, reward: float, cost: float, done: bool, corrected: bool, infeasible: bool) -> None:
        """One step's outcome, and SPI's window (:func:`cbfrl.metrics.spi_window`)."""
        from cbfrl.metrics import spi_window

        self.ret, self.cost, self.steps = self.ret + reward, self.cost + cost, self.steps + 1
        self.corrections, self.infeasible = self.corrections + corrected, self.infeasible + infeasible
        closes, score, self._first = spi_window(cost > 0, self.steps, done, self._first, xp=np)
        if closes:
            self.windows.append(int(score))


def _safe_task_episodes(task, policy: Policy, filtered: bool) -> Callable[[int, bool], _Episode]:
    """Episodes of a JAX-native task, one jitted step at a time (the filter on the host: the
    task's violation or rows, and :func:`cbfrl.project`)."""
    import jax
    import jax.numpy as jnp

    from cbfrl.envs.base import Box
    from cbfrl.projection import safe_argmax

    reset = jax.jit(lambda key: (s := task.reset(key), task.observe(s)))
    step = jax.jit(lambda s, a, t: (out := task.step(s, a, t), task.observe(out.state)))
    box = isinstance(task.actions, Box)
    if box:
        lo, hi = np.asarray(task.lo, np.float64), np.asarray(task.hi, np.float64)
        rows = jax.jit(task.rows) if task.rows is not None else None
    else:
        violation = jax.jit(task.violation) if task.violation is not None else None
    if filtered and (rows if box else violation) is None:
        raise ValueError(f"task {task.name!r} has no safety spec to filter with")
    margin, refine = float(policy.info.get("margin", 0.0)), int(policy.info.get("refine", 0))

    def choose(state, obs):
        """(executed action, corrected, infeasible)"""
        if box:
            u_pre = policy.scores(obs).astype(np.float64)
            u = np.clip(u_pre, lo, hi)
            if not filtered:
                return u, False, False

            def rows_at(v):
                return tuple(np.asarray(x, np.float64) for x in rows(state, jnp.asarray(v)))

            res = _filtered(u, *rows_at(u), rows_at, margin, lo, hi, refine)
            executed = np.asarray(res.u, np.float64)
            return executed, bool(np.abs(executed - u).max() > 1e-9), not bool(res.feasible)
        q = policy.scores(obs)
        greedy = int(np.argmax(q))
        if not filtered:
            return greedy, False, False
        v = np.asarray(violation(state))
        pick = safe_argmax(jnp.asarray(q), jnp.asarray(v <= 0), jnp.asarray(v))
        a = int(pick.action)
        return a, a != greedy, not bool(pick.feasible)

    def episode(seed: int, draw: bool) -> _Episode:
        ep = _Episode()
        state, obs = reset(jax.random.key(seed))
        if draw and task.render is not None:
            ep.frames.append(task.render(state))
        for t in range(task.horizon):
            a, corrected, infeasible = choose(state, np.asarray(obs))
            out, obs = step(state, jnp.asarray(a), t)
            state = out.state
            done = bool(out.terminated) or bool(out.violated) or t + 1 == task.horizon
            ep.record(float(out.reward), float(out.cost), done, corrected, infeasible)
            if draw and task.render is not None:
                ep.frames.append(task.render(state))
            if done:
                break
        return ep

    return episode


def _filtered(u, A, b, rows_at, margin: float, lo, hi, refine: int):
    """The training filter's input (``cbfrl.algos.po.networks.filter_input`` and its refinement):
    the clipped proposal ``u`` projected onto ``A u ≤ b − margin`` in the box, the rows linearised
    again where it lands (``rows_at``) up to ``refine`` times, stopping when they come back
    unchanged."""
    from cbfrl.projection import project

    res = project(u, A, b - margin, lo, hi)
    for _ in range(refine):
        A_k, b_k = rows_at(np.asarray(res.u, np.float64))
        if np.array_equal(A_k, A) and np.array_equal(b_k, b):
            break  # affine in u: the same rows wherever they are linearised
        A, b = A_k, b_k
        res = project(u, A, b - margin, lo, hi)
    return res


def _check_fits(policy: Policy, env: str, obs_dim: int, discrete: bool, outputs: int) -> None:
    """Refuse a task whose observations or actions are not the policy's, naming both."""
    kind = "discrete actions" if policy.kind == "argmax" else "a continuous input"
    theirs = "discrete actions" if discrete else "a continuous input"
    if (policy.kind == "argmax") != discrete:
        raise ValueError(f"the policy chooses {kind}; env {env!r} takes {theirs}")
    size = int(policy.net[-1]["b"].shape[0])
    if obs_dim != policy.obs_dim or outputs != size:
        what = "actions" if discrete else "input dimensions"
        raise ValueError(
            f"the policy was trained on observations of size {policy.obs_dim} and {size} {what}; "
            f"env {env!r} has observations of size {obs_dim} and {outputs} {what}"
        )


def _host_task_episodes(
    spec, policy: Policy, filtered: bool, draw: bool, env: str = ""
) -> Callable[[int, bool], _Episode]:
    """Episodes of a host task (:class:`~cbfrl.envs.base.HostTask`: MuJoCo, a Gymnasium env with
    a spec); the filter projects onto the rows at the proposal, as the host driver does (a
    discrete action: a⊥ by the spec's violation, as DQN's)."""
    from cbfrl.envs.gym_task import GymTask

    envs = spec.make(1, render=draw) if isinstance(spec, GymTask) else spec.make(1)
    discrete = bool(getattr(envs, "discrete", False))
    _check_fits(policy, env, envs.obs_dim, discrete, envs.n_actions if discrete else envs.act_dim)
    if discrete:
        return _discrete_host_episodes(spec, envs, policy, filtered)
    lo, hi = envs.lo, envs.hi
    margin, refine = float(policy.info.get("margin", 0.0)), int(policy.info.get("refine", 0))

    def episode(seed: int, draw: bool) -> _Episode:
        ep = _Episode()
        obs = envs.reset(0, seed)
        feasible = [True]

        def choose(A, b):
            def rows_at(v):
                return tuple(np.asarray(x, np.float64) for x in envs.rows(0, v))

            res = _filtered(np.clip(u_pre, lo, hi), A[0], b[0], rows_at, margin, lo, hi, refine)
            feasible[0] = bool(res.feasible)
            return np.asarray(res.u, np.float64)[None]

        if draw:
            ep.frames.append(envs.render(0))
        for t in range(spec.horizon):
            u_pre = policy.scores(obs).astype(np.float64)
            if filtered:
                u, ((obs, r, terminal, c),), _, _ = envs.step_all(u_pre[None], choose)
                corrected = bool(np.abs(u[0] - np.clip(u_pre, lo, hi)).max() > 1e-9)
            else:
                obs, r, terminal, c = envs.step(0, np.clip(u_pre, lo, hi))
                corrected, feasible[0] = False, True
            ep.record(r, c, terminal or t + 1 == spec.horizon, corrected, not feasible[0])
            if draw:
                ep.frames.append(envs.render(0))
            if terminal:
                break
        return ep

    return episode


def _discrete_host_episodes(spec, envs, policy: Policy, filtered: bool) -> Callable[[int, bool], _Episode]:
    from cbfrl.projection import safe_argmax

    def episode(seed: int, draw: bool) -> _Episode:
        ep = _Episode()
        obs = envs.reset(0, seed)
        if draw:
            ep.frames.append(envs.render(0))
        for t in range(spec.horizon):
            q = policy.scores(obs)
            a = greedy = int(np.argmax(q))
            infeasible = False
            if filtered:  # a⊥ (the least unsafe action, ties by q, when none is safe)
                v = envs.violation(0)
                pick = safe_argmax(q, v <= 0, v)
                a, infeasible = int(pick.action), not bool(pick.feasible)
            obs, r, terminal, c = envs.step(0, a)
            ep.record(r, c, terminal or c > 0 or t + 1 == spec.horizon, a != greedy, infeasible)
            if draw:
                ep.frames.append(envs.render(0))
            if terminal or c > 0:
                break
        return ep

    return episode


def write_video(path: Path, frames: list[np.ndarray], fps: int = 30) -> None:
    """``frames`` (H, W, 3) uint8 as a GIF (Pillow) or MP4 (imageio with ffmpeg), atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    if path.suffix.lower() == ".gif":
        from PIL import Image

        images = [Image.fromarray(np.asarray(f, np.uint8)) for f in frames]
        images[0].save(tmp, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    else:
        import importlib.util

        # imageio writes an .mp4 through its ffmpeg plugin (or PyAV); without either its own error
        # is four lines naming our temporary file
        plugins = ("imageio_ffmpeg", "av")
        if importlib.util.find_spec("imageio") is None or not any(map(importlib.util.find_spec, plugins)):
            raise ValueError("an .mp4 needs imageio with ffmpeg: pip install 'cbfrl[video]' (a .gif does not)")
        import imageio.v2 as imageio

        try:
            imageio.mimwrite(tmp, [np.asarray(f, np.uint8) for f in frames], fps=fps)
        except (ValueError, RuntimeError, OSError) as e:
            tmp.unlink(missing_ok=True)
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ValueError(f"cannot write {path}: {first}") from None
    tmp.replace(path)


_AS_RUN = tyro.conf.arg(help_behavior_hint="(default: as the run deploys it)")
_TRAINED = "(default: as the run trained)"


@dataclass(frozen=True)
class Eval:
    """Run a trained policy (RUN/policy.npz) on its run's task and print return, cost, SPI, the
    filter's correction rate and its infeasible steps."""

    run: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="RUN")]
    """A run directory (runs/<name>)."""
    episodes: int = 10
    """Evaluation episodes."""
    filter: Annotated[bool, tyro.conf.FlagCreatePairsOff, _AS_RUN] = False
    """Put the run's CBF filter on every action."""
    no_filter: Annotated[bool, tyro.conf.FlagCreatePairsOff, _AS_RUN] = False
    """Take the filter off."""
    video: Annotated[Path | None, tyro.conf.arg(metavar="PATH")] = None
    """Draw the first episode into this .gif or .mp4."""
    seed: int = 0
    """Seed of the episodes' resets."""
    refine: Annotated[int | None, tyro.conf.arg(metavar="N", help_behavior_hint=_TRAINED)] = None
    """The filter's re-linearisations at the filtered input."""
    margin: Annotated[float | None, tyro.conf.arg(metavar="M", help_behavior_hint=_TRAINED)] = None
    """Tighten the filter's rows by this much, in units of h."""
    env: Annotated[str | None, tyro.conf.arg(metavar="ENV", help_behavior_hint="(default: the run's)")] = None
    """Evaluate on this env instead of the run's (an env id of the run's algorithm or
    module:function; with --spec, any Gymnasium env)."""
    spec: Annotated[str | None, tyro.conf.arg(metavar="SPEC", help_behavior_hint="(default: the run's)")] = None
    """module:name of the SafetySpec of --env (or, alone, another spec for the run's env)."""


def main(argv: list[str]) -> int:
    """``cbfrl eval RUN [--episodes N] [--filter | --no-filter] [--video PATH] [--seed S]
    [--refine N] [--margin M] [--env ENV [--spec SPEC]]``."""
    import os

    args = tyro.cli(Eval, args=argv, prog="cbfrl eval")
    if args.filter and args.no_filter:
        print("cbfrl eval: --filter and --no-filter contradict each other; give one", file=sys.stderr)
        return 2
    if args.video is not None and "DISPLAY" not in os.environ:
        os.environ.setdefault("MUJOCO_GL", "egl")  # MuJoCo draws off-screen without a display
    try:
        result = evaluate(
            args.run,
            episodes=args.episodes,
            filter=True if args.filter else False if args.no_filter else None,
            video=args.video,
            seed=args.seed,
            env=args.env,
            spec=args.spec,
            refine=args.refine,
            margin=args.margin,
        )
    except (ValueError, TypeError, FileNotFoundError) as e:
        print(f"cbfrl eval: {e}", file=sys.stderr)
        return 2
    print(f"{args.run}: {result.line()}")
    if result.video is not None:
        print(f"video: {result.video}")
    return 0
