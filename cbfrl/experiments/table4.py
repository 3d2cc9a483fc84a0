"""Table 4 and the intersection's pictures (§5.4): Penalized-, Projected- and Guided-PO on the
unsignalized intersection, 10 independent instances each, tested on 100 fixed cases.

``cbfrl reproduce table4 [--instances 10] [--seed 0] [--paper-forms] [--out DIR]``. Each variant
trains its instances as one jitted run vmapped over their seeds (:func:`cbfrl.algos.po.jax_driver.train`),
evaluating every 1000 steps; then every trained instance drives the same 100 test cases (initial
scenes and noise types: none, observation noise, behaviour noise, in turn), deployed as it was
trained (Projected-PO through the QP (43) filter, Guided-PO with its compensator and the filter,
Penalized-PO with the policy alone, as in the paper). The filter is the default crossing filter,
which knows only the vehicles' positions and velocities and the declared bounds of their law
(``--filter oracle``: the ablation that reads their hidden future). ``--paper-forms`` adds the
paper's own forms as columns (:data:`PAPER_FORMS`). The table reports the indices over all
instances × cases: pass time of the successful episodes, success rate, mean acceleration ‖u‖
and mean |ϕ| ("jerk", rad); collisions and infeasible-QP steps are counted separately, and so
are the projected variants' reward steps and recoveries. The same cases are then driven by
hand-made drivers (:data:`REFERENCES`), with and without the filter, to show what QP (43) allows
without learning. Seeds from :data:`TUNING_SEEDS` up are where settings are chosen
(``benchmarks/table4_tuning.py``); a reported table uses a seed below. Written to ``OUT``:
``record.json`` (the variants' and the drivers' indices), ``curves.csv``, ``trajectories.png``
(test cases with the safety distance drawn) and ``episode.gif`` (one case, Projected-PO's policy
without and with the filter).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from cbfrl import plots, records, stats, sweep
from cbfrl.algos import po
from cbfrl.algos.po import jax_driver, networks
from cbfrl.checks import check_literals
from cbfrl.envs import intersection
from cbfrl.envs.base import SafeTask
from cbfrl.experiments import BASELINES, LABELS, TUNING_SEEDS, Cells, write_runs
from cbfrl.experiments import PO_VARIANTS as VARIANTS
from cbfrl.experiments.table4_figures import Drive, episode_gif, trajectories

Array = jax.Array
COST_LIMIT = 0.002
"""The baselines' limit on the cost per step (they act unfiltered, as Penalized-PO; a collision
costs 1 and ends the episode): one collision in 500 steps, about one episode in ten at the
training scenes' episode lengths."""
# Table 4 of the paper: Penalized / Projected / Guided.
PAPER = {
    "pass_time": (4.80, 4.32, 4.35),
    "success": (75.4, 96.9, 99.2),
    "acceleration": (1.28, 1.73, 1.65),
    "jerk": (0.16, 0.14, 0.13),
}
AGENT = po.Config(
    iterations=200,
    n_envs=8,
    n_steps=125,
    minibatches=5,
    eval_every=1,
    eval_episodes=10,
    delta=0.2,
    constraint_reach=0.9,
)
"""1000 transitions per iteration, so the evaluation every iteration is the paper's every 1000 steps;
200 of them. δ = 0.2, the budget, and ``constraint_reach`` 0.9 (a violated condition asks for at
most 0.9 of what a step within δ can give, so every update keeps a reward step) were chosen on
the tuning seed 1000 (``benchmarks/table4_tuning.py``; docs/reproduction.md lists the runs)."""
TRAIN = intersection.Scenario(obs_noise=0.2, behaviour_noise=1.0)
"""Training scenes: both kinds of noise, moderate."""


def training_task() -> SafeTask:
    """The training scenes with the default filter, as the columns' run directories name them."""
    return intersection.task(TRAIN)


def training_task_eq39() -> SafeTask:
    """The training scenes with eq (39)'s vehicle rows (the paper's forms' second filter)."""
    return intersection.task(replace(TRAIN, filter="eq39"))


PAPER_FORMS = {
    "projected-36": ("projected", "crossing"),
    "guided-32": ("guided", "crossing"),
    "projected-36-39": ("projected", "eq39"),
    "guided-32-39": ("guided", "eq39"),
}
"""``--paper-forms``' columns: (variant, vehicle rows). Projected-PO exactly as eq (36) (c = 0,
the expected margin, the step as it comes: no line search) and Guided-PO as eq (32)-(34) (φ the
sum of every previous compensation, decay 1, its RL part moved by that step), with the default
filter and with the paper's rows of eq (39)."""
FORM_LABELS = {
    "projected-36": "Projected-PO (36)",
    "guided-32": "Guided-PO (32)",
    "projected-36-39": "Projected-PO (36), rows (39)",
    "guided-32-39": "Guided-PO (32), rows (39)",
}
NOISE = {
    "none": intersection.Scenario(),
    "observation": intersection.Scenario(obs_noise=0.5),
    "behaviour": intersection.Scenario(behaviour_noise=2.0),
}
"""The test cases' noise types, assigned to the cases in turn."""


@dataclass(frozen=True)
class Table4(Cells):
    """Reproduce Table 4: PO variants on the unsignalized intersection."""

    instances: int = 10
    """Independently trained instances per variant."""
    cases: int = 100
    """Fixed test cases (initial scenes and noise types), the same for every variant."""
    out: Path = Path("runs/table4")
    """Folder for record.json, curves.csv, trajectories.png and episode.gif."""
    seed: int = 0
    """Seed of the instances' and the test cases' keys (the same for every variant); seeds from
    ``TUNING_SEEDS`` = 1000 up are the tuning range, where the defaults were chosen."""
    agent: po.Config = field(default_factory=lambda: AGENT)
    """PPO settings shared by every variant (the variant is set per column)."""
    baselines: bool = False
    """Add PPO-Lagrangian, CPO and PCPO (unfiltered, cost limit ``COST_LIMIT`` per step) beside
    the paper's three, with the same instances, budget and test cases."""
    paper_forms: bool = False
    """Add the paper's own forms beside the defaults: Projected-PO exactly as eq (36), Guided-PO
    as eq (32)-(34), each with the default filter and with eq (39)'s rows (``PAPER_FORMS``)."""
    filter: Literal["crossing", "oracle", "eq39"] = "crossing"
    """The default columns' vehicle rows (:class:`cbfrl.envs.intersection.Scenario`'s
    ``filter``): "oracle" proves the go part on the others' hidden future (an ablation)."""
    filter_sees: Literal["state", "observation"] = "state"
    """What the crossing filter measures: the exact positions and velocities, or the policy's
    noisy observation."""

    def __post_init__(self):
        super().__post_init__()
        if self.instances < 1:
            raise ValueError(f"instances must be ≥ 1, got {self.instances}")
        if self.cases < len(NOISE):
            raise ValueError(f"cases must be ≥ {len(NOISE)} (one per noise type), got {self.cases}")
        check_literals(self)

    @property
    def variants(self) -> tuple[str, ...]:
        """The table's columns: the paper's three, then the baselines and the paper's forms when
        asked for."""
        return VARIANTS + (BASELINES if self.baselines else ()) + (tuple(PAPER_FORMS) if self.paper_forms else ())

    def config(self, variant: str) -> po.Config:
        """The column's settings: Projected-PO executes through QP (43) (§5.4's safe projection),
        as Guided-PO does by construction; Penalized-PO acts unfiltered, as in the paper, and so do
        the baselines (on their cost limit). The paper's forms: eq (36) with c = 0 on the expected
        margin, no line search; Guided-PO's compensator the plain sum of eq (32)."""
        if variant in PAPER_FORMS:
            base = PAPER_FORMS[variant][0]
            form = replace(self.config(base), constraint_value=False, condition="margin", line_search=False)
            return replace(form, guide_decay=1.0) if base == "guided" else form
        config = replace(self.agent, variant=variant, shield=self.agent.shield or variant == "projected")
        return replace(config, cost_limit=COST_LIMIT) if variant in BASELINES else config

    def scenario(self, variant: str, base: intersection.Scenario) -> intersection.Scenario:
        """``base`` (a training or test scene) with the column's vehicle rows."""
        filter_ = PAPER_FORMS[variant][1] if variant in PAPER_FORMS else self.filter
        return replace(base, filter=filter_, filter_sees=self.filter_sees)


def drive(config: po.Config, sc: intersection.Scenario, learner: networks.Learner, key: Array) -> Drive:
    """One deterministic test episode of ``learner`` on the scene of ``key``, deployed as the
    config says (filtered through QP (43) when ``config.filtered``)."""
    return drive_with(config, sc, lambda obs: networks.act(config, learner, obs, key, deterministic=True).u_pre, key)


def drive_with(config: po.Config, sc: intersection.Scenario, propose, key: Array) -> Drive:
    """One test episode on the scene of ``key`` with the inputs ``propose(observation)``, deployed
    as ``config`` says."""
    lo, hi = jnp.full(2, -sc.tau_max), jnp.full(2, sc.tau_max)

    def body(c, _):
        s, alive, success, collision, t_success = c
        u_pre = propose(intersection.observe(sc, s))
        A, b = intersection.rows(sc, s, jnp.clip(u_pre, lo, hi))
        u, feasible = networks.filter_input(config, u_pre, A, b, lo, hi)
        out = intersection.step(sc, s, u)
        u_exec = out.state.u_prev  # after the env's own no-reversing cut
        now = (
            alive,
            jnp.linalg.norm(u_exec),
            jnp.abs(intersection.heading_angle(u_exec)),
            alive & ~feasible,
            alive & jnp.any(jnp.abs(u - jnp.clip(u_pre, lo, hi)) > 1e-6),
            jnp.min(intersection.distances(out.state)),
            out.state.p,
        )
        t_success = jnp.where(alive & out.terminated, out.state.t, t_success)
        c = (
            jax.tree.map(lambda x, y: jnp.where(alive, x, y), out.state, s),
            alive & ~(out.terminated | out.violated),
            success | (alive & out.terminated),
            collision | (alive & out.violated),
            t_success,
        )
        return c, now

    s0 = intersection.reset(sc, key)
    init = (s0, jnp.array(True), jnp.array(False), jnp.array(False), jnp.zeros((), jnp.int32))
    (_, _, success, collision, t_success), (alive, acc, phi, infeasible, corrected, dist, p) = jax.lax.scan(
        body, init, None, sc.horizon
    )
    steps = jnp.maximum(jnp.sum(alive), 1)
    indices = intersection.Indices(
        success=success,
        collision=collision,
        pass_time=jnp.where(success, t_success * sc.dt, jnp.nan),
        acceleration=jnp.sum(jnp.where(alive, acc, 0)) / steps,
        jerk=jnp.sum(jnp.where(alive, phi, 0)) / steps,
        infeasible=jnp.sum(infeasible),
        corrections=jnp.sum(corrected),
        min_distance=jnp.min(jnp.where(alive, dist, jnp.inf)),
    )
    return Drive(indices, p, alive)


def instance_keys(cfg: Table4) -> Array:
    """The instances' training keys: stream 0 of the seed (the test cases draw from stream 1, so
    no seed's instances share a key with any seed's cases)."""
    return jax.random.split(jax.random.fold_in(jax.random.key(cfg.seed), 0), cfg.instances)


def case_keys(cfg: Table4) -> dict[str, Array]:
    """The fixed test cases by noise type: case i has noise type i mod 3 and key i of the seed's
    stream 1."""
    keys = jax.random.split(jax.random.fold_in(jax.random.key(cfg.seed), 1), cfg.cases)
    return {name: keys[i :: len(NOISE)] for i, name in enumerate(NOISE)}


def test_instances(
    config: po.Config, learners: networks.Learner, cases: dict[str, Array], scenes: dict[str, intersection.Scenario]
) -> dict[str, Drive]:
    """Every instance (leading axis of ``learners``) on every case, per noise type (its scene in
    ``scenes``)."""

    def one(sc, learner, keys):
        return jax.vmap(lambda k: drive(config, sc, learner, k))(keys)

    every = jax.jit(jax.vmap(one, in_axes=(None, 0, None)), static_argnums=0)
    return {name: jax.device_get(every(scenes[name], learners, keys)) for name, keys in cases.items()}


REFERENCES = {
    "rule": (False, intersection.crossing_rule),
    "rule + QP (43)": (True, intersection.crossing_rule),
    "zero input + QP (43)": (True, lambda sc, obs: jnp.zeros(2)),
}
"""Hand-made drivers of the observation on the same test cases, with and without the filter: what
QP (43) itself allows (:func:`cbfrl.envs.intersection.crossing_rule` waits for a gap, then goes)."""


def test_references(cases: dict[str, Array], scenes: dict[str, intersection.Scenario]) -> dict[str, dict[str, Drive]]:
    """Each of :data:`REFERENCES` on every case, per noise type (its scene in ``scenes``)."""
    out = {}
    for name, (filtered, rule) in REFERENCES.items():
        config = po.Config(shield=filtered)

        @partial(jax.jit, static_argnums=0)
        def every(sc, keys, rule=rule, config=config):
            return jax.vmap(lambda k: drive_with(config, sc, lambda obs: rule(sc, obs), k))(keys)

        out[name] = {kind: jax.device_get(every(scenes[kind], keys)) for kind, keys in cases.items()}
    return out


def train_variant(job: tuple[Table4, str]):
    """One column: the variant's instances as one vmapped run; ``(learners, blocks)`` as numpy."""
    cfg, variant = job
    return train(cfg, variant, cfg.config(variant))


def train(cfg: Table4, variant: str, config: po.Config):
    """The column ``variant``'s instances (its scenes, ``cfg``'s keys) trained with ``config``."""
    task = intersection.task(cfg.scenario(variant, TRAIN))
    run = jax.jit(jax.vmap(lambda k: jax_driver.train(config, task, k)))
    return jax.device_get(run(instance_keys(cfg)))


def test_scenes(cfg: Table4, variant: str) -> dict[str, intersection.Scenario]:
    """The test cases' scenes by noise type, with the column's vehicle rows."""
    return {name: cfg.scenario(variant, sc) for name, sc in NOISE.items()}


def summarize(drives: dict[str, Drive]) -> dict:
    """The table's indices over instances × cases (and per noise type, the success rate)."""
    ind = jax.tree.map(
        lambda *xs: np.concatenate([np.asarray(x).reshape(-1) for x in xs]), *(d.indices for d in drives.values())
    )
    success = ind.success.astype(bool)
    return {
        "pass_time": float(np.nanmean(ind.pass_time)) if success.any() else None,  # no success, no time
        "success": 100 * float(success.mean()),
        "acceleration": float(ind.acceleration.mean()),
        "jerk": float(ind.jerk.mean()),
        "collision": 100 * float(ind.collision.mean()),
        "infeasible_steps": int(ind.infeasible.sum()),
        "collisions_with_infeasible_step": int(np.sum(ind.collision.astype(bool) & (ind.infeasible > 0))),
        "corrections": int(ind.corrections.sum()),
        "episodes": int(success.size),
        "success_by_noise": {k: 100 * float(np.mean(np.asarray(d.indices.success))) for k, d in drives.items()},
    } | by_instance(drives)


def by_instance(drives: dict[str, Drive]) -> dict:
    """A learned column's success and collision rate (%) per instance, over all its cases (the
    drives' leading axis is the instance; the hand-made drivers have none)."""
    success = [np.asarray(d.indices.success) for d in drives.values()]
    if success[0].ndim < 2:
        return {}
    collision = [np.asarray(d.indices.collision) for d in drives.values()]
    return {
        "success_by_instance": (100 * np.concatenate(success, axis=1).astype(float).mean(axis=1)).tolist(),
        "collision_by_instance": (100 * np.concatenate(collision, axis=1).astype(float).mean(axis=1)).tolist(),
    }


def comparisons(results: dict) -> list[str]:
    """Every other learned column's success against Penalized-PO's: the difference of the means
    over instances with its Welch 95 % interval, and what it allows to claim."""
    if "penalized" not in results or len(results["penalized"].get("success_by_instance", ())) < 2:
        return []
    base = results["penalized"]["success_by_instance"]
    out = []
    for v, r in results.items():
        if v == "penalized" or len(r.get("success_by_instance", ())) < 2:
            continue
        iv = stats.welch_interval(r["success_by_instance"], base)
        out.append(f"{label(v)} {iv.difference:+.1f} [{iv.low:+.1f}, {iv.high:+.1f}] ({stats.verdict(iv)})")
    return out


def label(variant: str) -> str:
    return FORM_LABELS.get(variant) or LABELS[variant]


def run(cfg: Table4, console: Console | None = None) -> dict:
    """Train and test every variant; write the record and pictures; return the results."""
    console = console or Console(markup=False)  # (--out and names print as they are)
    start = time.perf_counter()
    if cfg.seed >= TUNING_SEEDS:
        console.print(f"seed {cfg.seed} is in the tuning range (≥ {TUNING_SEEDS}): not a reported table")
    trained: dict[str, tuple] = {}
    with Progress(console=console, transient=True) as progress:
        variants = cfg.variants
        what = f"{len(variants)} variants × {cfg.instances} instances"
        bar = progress.add_task(f"Table 4: {what}", total=2 * len(variants))
        jobs = [(cfg, v) for v in variants]

        def done(i, result):
            trained[variants[i]] = result
            progress.advance(bar)

        sweep.parallel_map(
            train_variant, jobs, backend=cfg.backend, workers=cfg.workers, ray_address=cfg.ray_address, on_done=done
        )
        cases = case_keys(cfg)
        results, drives = {}, {}
        for v in variants:
            learners, blocks = trained[v]
            step = blocks.extra  # the policy steps' invariants (updates.StepSummary)
            sc = cfg.scenario(v, TRAIN)
            env = f"{__name__}:training_task" + ("_eq39" if sc.filter == "eq39" else "")
            seen = (
                f"; the filter {sc.filter!r} sees the {sc.filter_sees}"
                if sc.filter == "oracle" or sc.filter_sees != "state"
                else ""
            )
            source = f"cbfrl reproduce table4 (keys: instance_keys of seed {cfg.seed}{seen})"
            write_runs(cfg.out, "ppo", env, cfg.config(v), blocks, f"ppo-Intersection-{v}", source)
            drives[v] = test_instances(cfg.config(v), learners, cases, test_scenes(cfg, v))
            results[v] = summarize(drives[v]) | {
                "eval_step": np.asarray(blocks.eval.step[0]).tolist(),
                "ner_curve": np.asarray(blocks.eval.ner).tolist(),
                "collision_curve": np.asarray(blocks.eval.violation_rate).tolist(),
                "kl_max": float(np.max(step.kl_max)),
                "updates": cfg.agent.iterations * cfg.instances,
                "recoveries": int(np.sum(step.recoveries)),
                "reward_steps": int(np.sum(step.reward_steps)),
                # (the baselines' binding steps are on their cost constraint, not the trust region)
                **(
                    {"cost_binds": int(np.sum(step.cost_binds))}
                    if v in BASELINES
                    else {"bounded": int(np.sum(step.bounded))}
                ),
                "alpha_min": float(np.min(step.alpha_min)),
                "guide_norm_curve": np.asarray(step.guide_norm).tolist(),
                "row_a_max": float(np.max(step.row_a_max)),
                "row_b_max": float(np.max(step.row_b_max)),
            }
            progress.advance(bar)
        references = {name: summarize(d) for name, d in test_references(cases, test_scenes(cfg, "projected")).items()}
        # the pictures: Projected-PO's first instance without the filter and (as trained) with it
        learner0 = jax.tree.map(lambda x: x[0], trained["projected"][0])
        alone = test_instances(
            replace(cfg.config("projected"), shield=False),
            jax.tree.map(lambda x: x[None], learner0),
            cases,
            test_scenes(cfg, "projected"),
        )
        with_filter = jax.tree.map(lambda x: x[:1], drives["projected"])
    seconds = time.perf_counter() - start
    write_outputs(cfg, results, references, drives, (alone, with_filter), seconds)
    console.print(f"vehicle rows: {cfg.filter!r} (the filter sees the {cfg.filter_sees}); seed {cfg.seed}")
    console.print(table(results))
    console.print(reference_table(references))
    console.print(
        "collisions (% of test episodes): "
        + ", ".join(f"{label(v)} {r['collision']:.1f}" for v, r in results.items())
        + "; infeasible QP steps: "
        + ", ".join(f"{label(v)} {r['infeasible_steps']}" for v, r in results.items())
    )
    delta = cfg.agent.delta
    console.print(
        "policy steps: "
        + "; ".join(
            f"{label(v)} max KL {r['kl_max']:.4f} ({r['kl_max'] / delta:.2f} δ), "
            + (
                f"{r['cost_binds']} binding the cost"
                if v in BASELINES
                else f"{r['bounded']} on the trust region's boundary"
            )
            + f", {r['recoveries']} recoveries, min α {r['alpha_min']:.3g}"
            for v, r in results.items()
            if v not in ("penalized", "lagrangian")  # PPO's KL is not bounded by δ
        )
    )
    console.print(
        "reward steps / recoveries (% of updates): "
        + "; ".join(
            f"{label(v)} {100 * r['reward_steps'] / r['updates']:.1f} / {100 * r['recoveries'] / r['updates']:.1f}"
            for v, r in results.items()
            if cfg.config(v).variant in ("projected", "guided")
        )
    )
    spread = [
        f"{label(v)} {np.mean(r['success_by_instance']):.1f} ± {np.std(r['success_by_instance'], ddof=1):.1f}"
        for v, r in results.items()
        if len(r.get("success_by_instance", ())) >= 2
    ]
    if spread:
        console.print("success per instance (%, mean ± std over instances): " + "; ".join(spread))
    if lines := comparisons(results):
        console.print("success minus Penalized-PO's (points, Welch 95 % over instances): " + "; ".join(lines))
    rows_a = max(r["row_a_max"] for r in results.values())
    rows_b = max(r["row_b_max"] for r in results.values())
    console.print(f"QP (43) rows recorded in training: max |A| {rows_a:.3g}, max |b| {rows_b:.3g} (bound 2 τ_max)")
    phi = np.asarray(results["guided"]["guide_norm_curve"])
    console.print(f"Guided-PO's compensator: mean ‖φ‖ {phi[:, 0].mean():.3f} after the first update, ", end="")
    console.print(f"{phi.max(axis=1).mean():.3f} at its largest, {phi[:, -1].mean():.3f} at the end (m/s²)")
    console.print(f"{seconds:.1f} s; record, curves and pictures in {cfg.out}/")
    return results


def write_outputs(
    cfg: Table4, results: dict, references: dict, drives: dict, gif: tuple[dict, dict], seconds: float
) -> None:
    cfg_dict = asdict(cfg)
    cfg_dict["out"] = str(cfg.out)
    agents = {v: asdict(cfg.config(v)) for v in cfg.variants}
    body = {"config": cfg_dict, "agents": agents, "train_scenario": asdict(cfg.scenario("projected", TRAIN))}
    body |= {"noise": {k: asdict(v) for k, v in NOISE.items()}, "seconds": seconds, "results": results}
    body |= {"references": references, "paper": PAPER}
    records.write_record(cfg.out / "record.json", "table4", body)
    rows = [
        (v, seed, step, ner, coll)
        for v, r in results.items()
        for seed, (ners, colls) in enumerate(zip(r["ner_curve"], r["collision_curve"], strict=True))
        for step, ner, coll in zip(r["eval_step"], ners, colls, strict=True)
    ]
    records.write_csv(cfg.out / "curves.csv", ("variant", "instance", "step", "ner", "collision_rate"), rows)
    panels = {
        name: {label(v): (r["eval_step"], np.asarray(r[key], float)) for v, r in results.items()}
        for name, key in (("NER", "ner_curve"), ("evaluation collision rate", "collision_curve"))
    }
    plots.learning_curves(panels, cfg.out / "curves.png", xlabel="environment step", ylabel={k: k for k in panels})
    trajectories(drives["guided"]["none"], cfg.out / "trajectories.png", "Guided-PO, instance 0, noise-free cases")
    episode_gif(*gif, cfg.out / "episode.gif")


def table(results: dict) -> Table:
    """Table 4 in the paper's layout: ours, with the paper's value in brackets."""
    t = Table(title="Table 4  intersection: ours [paper]")
    t.add_column("Index")
    for v in results:
        t.add_column(label(v), justify="right")
    names = {"pass_time": "Pass time (s)", "success": "Success rate (%)", "acceleration": "Average acceleration (m/s²)"}
    names["jerk"] = "Average jerk (rad)"
    for key, name in names.items():
        cells = []
        for v in results:
            ours = "n/a" if results[v][key] is None else f"{results[v][key]:.2f}"
            base = PAPER_FORMS[v][0] if v in PAPER_FORMS else v
            cells.append(f"{ours} [{PAPER[key][VARIANTS.index(base)]:.2f}]" if base in VARIANTS else ours)
        t.add_row(name, *cells)
    t.add_row("Collisions (%)", *(f"{results[v]['collision']:.2f}" for v in results))
    return t


def reference_table(references: dict) -> Table:
    """The hand-made drivers on the same test cases: what the filter allows without learning."""
    t = Table(title="Hand-made drivers on the same cases")
    for col in ("Driver", "Success (%)", "Collisions (%)", "Pass time (s)", "Infeasible QP steps"):
        t.add_column(col, justify="left" if col == "Driver" else "right")
    for name, r in references.items():
        time_ = "n/a" if r["pass_time"] is None else f"{r['pass_time']:.2f}"
        t.add_row(name, f"{r['success']:.1f}", f"{r['collision']:.1f}", time_, str(r["infeasible_steps"]))
    return t


def main(cfg: Table4) -> None:
    run(cfg)
