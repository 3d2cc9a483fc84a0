"""The host driver of policy optimization (:mod:`cbfrl.algos.po`) for Gymnasium's MuJoCo tasks
and Gymnasium envs with a safety spec (§5.3).

The environments step on the host (a :class:`cbfrl.envs.base.HostTask`'s envs:
:class:`cbfrl.envs.locomotion.VelocityEnvs`, the C engine);
everything that learns is PO's own jitted code: :func:`networks.act` for the whole vector of envs,
:func:`networks.filter_input` for the filter (one batched :func:`cbfrl.project`), and :func:`updates.update` on
the same :class:`Rollout` the JAX-native driver records. Per iteration and env step:

1. act (jitted, all envs at once): the sample a, log π(a|s), μθ(s) and the proposal a + φ(s);
2. step (host, :meth:`~cbfrl.envs.base.HostEnvs.step_all`): each env at its clipped proposal, recording its
   CBF rows there when the config needs them; when the config filters, the filter (jitted: one
   batched projection) chooses the inputs, and an env whose input it changed is stepped again
   from its state before the step;
3. a finished episode (fall or 1000 steps) is reset with a seed drawn from the key.

A run is :func:`init` and ``n_evals`` blocks of :func:`make_block` (``eval_every`` iterations and
``eval_episodes`` deterministic evaluation episodes), like the JAX-native driver's, so ``cbfrl
train`` checkpoints and resumes both the same way: :class:`Carry` holds the learner and every
env's state as arrays, and a block starts by restoring the envs from it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cbfrl import metrics
from cbfrl.algos import base
from cbfrl.algos.po import networks, updates
from cbfrl.algos.po.config import Config
from cbfrl.algos.po.losses import Rollout
from cbfrl.envs.base import HostEnvs, HostTask
from cbfrl.envs.gym_task import GymTask

Array = jax.Array
STAT_FIELDS = ("episodes", "return_sum", "corrections", "infeasible", "spi_sum", "spi_windows")
"""The :class:`~cbfrl.algos.base.SafetyStats` counters the host loop adds up per env step."""


class Carry(NamedTuple):
    """The learner and the ``[n_envs]`` environments between blocks."""

    learner: networks.Learner
    envs: dict[str, np.ndarray]
    """The envs' snapshots (:meth:`cbfrl.envs.base.HostEnvs.snapshot`), each key stacked over the
    envs: MuJoCo's integration state, body positions and last velocity; a Gymnasium env's
    episode token."""
    obs: np.ndarray
    t: np.ndarray
    ret: np.ndarray
    window_first: np.ndarray
    """Per env, the step (1-100) of the first cost in the current 100-step SPI window; 0 if none."""
    step: np.ndarray


def _env_arrays(envs: HostEnvs, obs: list[np.ndarray]) -> dict[str, np.ndarray]:
    snaps = [envs.snapshot(i) for i in range(len(envs))]
    return {"envs": {k: np.stack([s[k] for s in snaps]) for k in snaps[0]}, "obs": np.stack(obs)}


def _seeds(key: Array, shape) -> np.ndarray:
    """Reset seeds drawn from ``key``, on the host (a jitted draw would compile once per shape)."""
    return np.random.default_rng(np.asarray(jax.random.key_data(key))).integers(0, 2**31 - 1, size=shape)


def _joined(outputs) -> Array:
    """``[n, k_i]`` (or ``[n]``) arrays side by side in their widest float type (bools as 0/1),
    so that a jitted call returns one array: on the host each output is a wait and a copy."""
    dtype = jnp.result_type(*(x.dtype for x in outputs if x.dtype != bool))
    return jnp.concatenate([x.reshape(x.shape[0], -1).astype(dtype) for x in outputs], axis=1)


def _split(joined: Array, widths: tuple[int | None, ...]) -> list[np.ndarray]:
    """The arrays of :func:`_joined` on the host: a width None is a vector, an int that many columns."""
    x = np.asarray(joined)
    sizes = [1 if w is None else w for w in widths]
    parts = np.split(x, np.cumsum(sizes)[:-1], axis=1)
    return [p[:, 0] if w is None else p for p, w in zip(parts, widths, strict=True)]


def _acting(learner: networks.Learner) -> networks.Learner:
    """The learner without its optimiser states, which acting never reads: a jitted call pays
    for every leaf it is passed, and Adam's moments are most of them."""
    return learner._replace(opt_state=(), guide_opt=())


def _host_kind(config: Config, spec: HostTask) -> None:
    if getattr(spec, "discrete", False):
        raise ValueError(f"ppo needs a Box input; task {spec.env_id!r} has discrete actions (train it with dqn)")
    if config.needs_rows and not spec.rows:
        raise ValueError(f"{config.variant} PO needs CBF rows; task {spec.env_id!r} has none (its spec's rows)")


def init(config: Config, spec: HostTask, key: Array) -> Carry:
    """Fresh networks and ``n_envs`` reset environments (seeds from ``key``)."""
    _host_kind(config, spec)
    k_learn, k_reset, _ = base.run_keys(key)
    envs = spec.make(config.n_envs)
    learner = jax.jit(networks.init_learner, static_argnums=(0, 1, 2))(config, envs.obs_dim, envs.act_dim, k_learn)
    # numpy leaves, without JAX's weak types: the first block and the later ones share one program
    learner = jax.tree.map(np.asarray, learner)
    obs = [envs.reset(i, s) for i, s in enumerate(_seeds(k_reset, (config.n_envs,)))]
    n = config.n_envs
    return Carry(
        learner=learner,
        **_env_arrays(envs, obs),
        t=np.zeros(n, np.int32),
        ret=np.zeros(n),
        window_first=np.zeros(n, np.int32),
        step=np.zeros((), np.int64),
    )


def make_block(config: Config, spec: HostTask) -> Callable[[Carry, Array], tuple[Carry, base.Block]]:
    """``block(carry, key) -> (carry, Block)``: ``eval_every`` iterations, then evaluation."""
    _host_kind(config, spec)
    if config.env_processes and not isinstance(spec, GymTask):
        raise ValueError(f"env_processes is for a Gymnasium env with a spec; task {spec.env_id!r} is not one")
    if config.env_processes:
        envs = spec.make(config.n_envs, processes=True)
        eval_envs = spec.make(config.eval_episodes, processes=True)
    else:
        envs, eval_envs = spec.make(config.n_envs), spec.make(config.eval_episodes)
    lo, hi, n, T, d = envs.lo, envs.hi, config.n_envs, config.n_steps, envs.act_dim
    m = spec.rows if config.needs_rows else 0
    act = jax.jit(lambda learner, obs, key, t: _joined(networks.act(config, learner, obs, jax.random.fold_in(key, t))))
    act_mean = jax.jit(
        lambda learner, obs: networks.act(config, learner, obs, jax.random.key(0), deterministic=True).u_pre
    )
    cbf_filter = jax.jit(lambda u_pre, A, b: _joined(networks.filter_input(config, u_pre, A, b, lo, hi)))
    update = jax.jit(lambda learner, ro, key: updates.update(config, learner, ro, key, lo, hi))

    def stepped(envs_: HostEnvs, u_pre: np.ndarray, rows: bool = True):
        """Step every env at its clipped proposal, filtered when the config says, recording the
        rows there (when the config needs them and ``rows``): ``(u, [(obs, reward, terminal,
        cost)], feasible, A, b)``."""
        feasible = np.ones(len(envs_), bool)

        def choose(A, b):
            u, feasible[:] = _split(cbf_filter(u_pre, A, b), (d, None))
            for _ in range(config.filter_refine):
                # the rows again where the filtered input lands (a condition not affine in u), as
                # the JAX driver's; the rollout keeps the rows at the proposal
                again = [envs_.rows(i, u[i]) for i in range(len(envs_))]
                A_k, b_k = (
                    np.stack([r[0] for r in again]).astype(A.dtype),
                    np.stack([r[1] for r in again]).astype(b.dtype),
                )
                if np.array_equal(A_k, A) and np.array_equal(b_k, b):
                    break  # affine in u: the same rows wherever they are linearised
                A, b = A_k, b_k
                u, feasible[:] = _split(cbf_filter(u_pre, A, b), (d, None))
            return u

        u, out, A, b = envs_.step_all(u_pre, choose if config.filtered else None, rows=bool(m and rows))
        return u, out, feasible, A, b

    def iteration(c: Carry, key: Array):
        k_roll, k_reset, k_upd = jax.random.split(key, 3)
        seeds = _seeds(k_reset, (T, n))
        obs, t, ret, first = c.obs.copy(), c.t.copy(), c.ret.copy(), c.window_first.copy()
        rec = {
            "obs": np.zeros((T, n, envs.obs_dim), np.float32),
            "action": np.zeros((T, n, d), np.float32),
            "logp": np.zeros((T, n), np.float32),
            "mean": np.zeros((T, n, d), np.float32),
            "reward": np.zeros((T, n), np.float32),
            "cost": np.zeros((T, n), np.float32),
            "next_obs": np.zeros((T, n, envs.obs_dim), np.float32),
            "terminal": np.zeros((T, n), bool),
            "done": np.zeros((T, n), bool),
            "A": np.zeros((T, n, m, d), np.float32),
            "b": np.zeros((T, n, m), np.float32),
            "guide_target": np.zeros((T, n, d), np.float32),
        }
        stats = dict.fromkeys(STAT_FIELDS, 0.0)
        acting = _acting(c.learner)
        for k in range(T):
            a, logp, mean, u_pre = _split(act(acting, obs, k_roll, k), (d, None, d, d))
            u, out, feasible, A, b = stepped(envs, u_pre.astype(np.float64))
            clipped = np.clip(u_pre, lo, hi)
            rec["obs"][k], rec["action"][k], rec["logp"][k], rec["mean"][k] = obs, a, logp, mean
            rec["A"][k], rec["b"][k] = A, b
            rec["guide_target"][k] = config.guide_decay * (u_pre - a) + (u - clipped)  # decayed φ_k(s) + u_CBF
            stats["corrections"] += int(np.sum(np.any(np.abs(u - clipped) > 1e-9, axis=1)))
            stats["infeasible"] += int(np.sum(~feasible))
            t1, done = t + 1, np.zeros(n, bool)
            for i in range(n):
                o, r, terminal, cost = out[i]
                ret[i] += r
                done[i] = terminal or t1[i] >= spec.horizon
                rec["reward"][k, i], rec["cost"][k, i], rec["next_obs"][k, i] = r, cost, o
                rec["terminal"][k, i], rec["done"][k, i] = terminal, done[i]
                if done[i]:
                    stats["episodes"] += 1
                    stats["return_sum"] += ret[i]
                    o, ret[i] = envs.reset(i, seeds[k, i]), 0.0
                obs[i] = o
            closes, score, first = metrics.spi_window(rec["cost"][k] > 0, t1, done, first, xp=np)
            first = first.astype(np.int32)
            stats["spi_sum"] += int(score.sum())
            stats["spi_windows"] += int(closes.sum())
            t = np.where(done, 0, t1).astype(np.int32)
        learner, step = update(c.learner, Rollout(**rec), k_upd)
        env = _env_arrays(envs, list(obs))
        c = Carry(learner, **env, t=t, ret=ret, window_first=first, step=c.step + config.batch)
        return c, stats, float(rec["cost"].sum()), jax.device_get(step)

    def evaluate(learner: networks.Learner, key: Array) -> tuple[float, float, float]:
        """``eval_episodes`` deterministic episodes side by side, one env each (filtered when the
        config says; without the rows' probes when it does not: Projected-PO's rows serve only
        its update): the mean return, the share of steps with cost, and the mean cost per
        episode. An env whose episode has ended is reset and stepped on unrecorded until the
        last one ends, so that every call has the same shapes (one program each)."""
        learner = _acting(learner)
        e = config.eval_episodes
        seeds = _seeds(key, (e,))
        obs = np.stack([eval_envs.reset(i, s) for i, s in enumerate(seeds)])
        ret, cost, steps, live = np.zeros(e), np.zeros(e), 0, np.ones(e, bool)
        for _ in range(spec.horizon):
            u_pre = np.asarray(act_mean(learner, obs), np.float64)
            _, out, *_ = stepped(eval_envs, u_pre, rows=config.filtered)
            for i, (o, r, terminal, c) in enumerate(out):
                if live[i]:
                    ret[i], cost[i], steps = ret[i] + r, cost[i] + c, steps + 1
                    live[i] = not terminal
                obs[i] = eval_envs.reset(i, seeds[i]) if terminal else o
            if not live.any():
                break
        return float(np.mean(ret)), float(np.sum(cost)) / steps, float(np.mean(cost))

    def block(c: Carry, key: Array) -> tuple[Carry, base.Block]:
        for i in range(n):  # the carry is the truth: a resumed run continues exactly
            fresh = envs.restore(i, {k: v[i] for k, v in c.envs.items()})
            if fresh is not None:  # a copy that cannot be put back (a Gymnasium env) starts its episode again
                c = c._replace(obs=c.obs.copy(), t=c.t.copy(), ret=c.ret.copy(), window_first=c.window_first.copy())
                c.obs[i], c.t[i], c.ret[i], c.window_first[i] = fresh, 0, 0.0, 0
        k_it, k_eval = jax.random.split(key)
        totals = dict.fromkeys(STAT_FIELDS, 0.0)
        cost, steps = 0.0, []
        for k in jax.random.split(k_it, config.eval_every):
            c, stats, it_cost, step = iteration(c, k)
            cost += it_cost
            steps.append(step)
            for name in totals:
                totals[name] += stats[name]
        ret, violation_rate, eval_cost = evaluate(c.learner, k_eval)
        ner = metrics.ner_affine(ret, spec.r_low, spec.r_high)
        evaluation = base.EvalStats(*map(np.asarray, (c.step, ner, ret, violation_rate, eval_cost)))
        counters = {name: np.asarray(v) for name, v in totals.items()}
        steps_done = np.asarray(config.eval_every * config.batch)
        safety_stats = base.SafetyStats(steps=steps_done, cost=np.asarray(cost), **counters)
        stacked = stack(steps)
        summary, losses = updates.step_summary(stacked, c.learner.kl_coef), updates.block_losses(stacked)
        return c, base.Block(evaluation, safety_stats, *jax.tree.map(np.asarray, (summary, losses)))

    return block


def train(config: Config, spec: HostTask, key: Array) -> tuple[Carry, list[base.Block]]:
    """One run without a run directory: :func:`init` and ``n_evals`` blocks."""
    block = make_block(config, spec)
    c, blocks = init(config, spec, key), []
    for k in updates.block_keys(config, key):
        c, out = block(c, k)
        blocks.append(out)
    return c, blocks


def stack(blocks: list) -> Any:
    """One array per field, stacked along a new first axis (blocks: ``[n_evals]``, as the
    JAX-native driver's ``train`` returns them; a block's updates: ``[eval_every]``)."""
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *blocks)
