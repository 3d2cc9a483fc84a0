"""The JAX-native driver of policy optimization (:mod:`cbfrl.algos.po`): any :class:`~cbfrl.envs.base.SafeTask` with a
continuous input (classic control's push, force or torque, the intersection), as one jitted run.

An iteration is a ``lax.scan`` rollout of ``n_steps`` steps of ``n_envs`` environments (:func:`act`
proposes, the filter projects when the config says, the task steps, a finished episode resets)
and one :func:`updates.update`; a block is ``eval_every`` iterations and a deterministic evaluation;
:func:`train` is :func:`init` and the ``lax.scan`` of ``n_evals`` blocks: one pure function of
``(config, task, key)``, vmapped over seeds. The MuJoCo tasks step on the host instead
(:mod:`cbfrl.algos.po.host_driver`); both drivers hand the same :class:`Rollout` to the same update.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from cbfrl import metrics
from cbfrl.algos import base
from cbfrl.algos.po import networks, updates
from cbfrl.algos.po.config import Config
from cbfrl.algos.po.losses import Rollout
from cbfrl.algos.po.steps import StepStats
from cbfrl.envs.base import Box, SafeTask, Step, require

Array = jax.Array


class _Env(NamedTuple):
    state: Array
    t: Array
    ret: Array


class _Carry(NamedTuple):
    env: _Env
    """``[n_envs]`` environments."""
    learner: networks.Learner
    step: Array


def init(config: Config, task: SafeTask, key: Array) -> _Carry:
    """Fresh networks, an optimizer, a unit normaliser and ``n_envs`` reset environments of a
    :class:`~cbfrl.envs.base.SafeTask` with a continuous input (and ``rows`` when the config
    needs them)."""
    task = _checked(config, task)
    k_learn, k_reset, _ = base.run_keys(key)
    learner = networks.init_learner(config, task.obs_dim, task.act_dim, k_learn)
    states = jax.vmap(task.reset)(jax.random.split(k_reset, config.n_envs))
    zero = jnp.zeros((config.n_envs,))
    env = _Env(states, jnp.zeros((config.n_envs,), jnp.int32), zero)
    return _Carry(env, learner, jnp.zeros((), jnp.int32))


def _checked(config: Config, task: SafeTask) -> SafeTask:
    return require(task, Box, "rows" if config.needs_rows else None, "policy optimization")


def _bounds(task: SafeTask) -> tuple[Array, Array]:
    return jnp.asarray(task.lo), jnp.asarray(task.hi)


def _rows(config: Config, task: SafeTask, state: Array, u_pre: Array) -> tuple[Array, Array]:
    if not config.needs_rows:
        return jnp.zeros((0, task.act_dim)), jnp.zeros((0,))
    lo, hi = _bounds(task)
    return task.rows(state, jnp.clip(u_pre, lo, hi))


class _Outcome(NamedTuple):
    """One env step as the rollout and the statistics see it."""

    out: Step
    terminal: Array
    """The episode ended by the task or a violation (no bootstrap)."""
    done: Array
    ret: Array
    """The episode's return up to this step."""
    corrected: Array
    """The filter changed the (clipped) input."""
    infeasible: Array
    """The filter's QP was infeasible (the least-violation input was executed)."""
    closes: Array
    score: Array
    """SPI's window (:func:`cbfrl.metrics.spi_window`)."""
    A: Array
    b: Array
    """The CBF rows at the state (none when the config needs none)."""
    u_cbf: Array
    """The filter's correction of the clipped input."""


def _env_step(config: Config, task: SafeTask, env: _Env, u_pre: Array, reset_state: Array) -> tuple[_Env, _Outcome]:
    """One step of one env with the proposed input (clipped, then filtered when the config says)."""
    lo, hi = _bounds(task)
    A, b = _rows(config, task, env.state, u_pre)
    u_exec, feasible = networks.filter_input(config, u_pre, A, b, lo, hi)
    for _ in range(config.filter_refine if config.filtered else 0):
        # the rows again where the filtered input lands (a condition not affine in u); the
        # rollout keeps the rows at the proposal, the ones the policy's own condition is taken on
        u_exec, feasible = networks.filter_input(config, u_pre, *task.rows(env.state, u_exec), lo, hi)
    out = task.step(env.state, u_exec, env.t)
    t1 = env.t + 1
    terminal = out.terminated | out.violated
    done = terminal | (t1 >= task.horizon)
    ret = env.ret + out.reward
    fresh = _Env(reset_state, jnp.zeros((), jnp.int32), jnp.zeros(()))
    nxt = jax.tree.map(lambda x, y: jnp.where(done, x, y), fresh, _Env(out.state, t1, ret))
    corrected = jnp.any(jnp.abs(u_exec - jnp.clip(u_pre, lo, hi)) > 1e-9)
    closes, score, _ = metrics.spi_window(out.violated, t1, done)  # a violation ends the episode
    u_cbf = u_exec - jnp.clip(u_pre, lo, hi)
    return nxt, _Outcome(out, terminal, done, ret, corrected, ~feasible, closes, score, A, b, u_cbf)


def evaluate(config: Config, task: SafeTask, learner: networks.Learner, key: Array):
    """Episodes with the mean action (filtered when the config says so): (mean return, violation rate)."""

    def episode(key):
        def body(c, _):
            env, alive, ret, violated = c
            u_pre = networks.act(config, learner, task.observe(env.state), key, deterministic=True).u_pre
            nxt, o = _env_step(config, task, env, u_pre, env.state)
            return (
                nxt,
                alive & ~o.done,
                ret + jnp.where(alive, o.out.reward, 0.0),
                violated | (alive & o.out.violated),
            ), None

        env = _Env(task.reset(key), jnp.zeros((), jnp.int32), jnp.zeros(()))
        (_, _, ret, violated), _ = lax.scan(
            body, (env, jnp.array(True), jnp.zeros(()), jnp.array(False)), None, task.horizon
        )
        return ret, violated

    ret, violated = jax.vmap(episode)(jax.random.split(key, config.eval_episodes))
    return jnp.mean(ret), jnp.mean(violated)


def iteration(
    config: Config, task: SafeTask, c: _Carry, key: Array
) -> tuple[_Carry, tuple[base.SafetyStats, StepStats]]:
    """One rollout of ``n_steps × n_envs`` transitions and one :func:`updates.update` of the variant:
    the rollout's counters and what the update measured."""
    k_roll, k_reset, k_upd = jax.random.split(key, 3)

    def rollout_step(env, xs):
        k, k_r = xs
        obs = jax.vmap(task.observe)(env.state)
        a, logp, mean, u_pre = networks.act(config, c.learner, obs, k)
        phi = u_pre - a
        resets = jax.vmap(task.reset)(jax.random.split(k_r, config.n_envs))
        env, o = jax.vmap(lambda e, u, r: _env_step(config, task, e, u, r))(env, u_pre, resets)
        next_obs = jax.vmap(task.observe)(o.out.state)
        target = config.guide_decay * phi + o.u_cbf
        ro = Rollout(
            obs=obs,
            action=a,
            logp=logp,
            mean=mean,
            reward=o.out.reward,
            cost=o.out.cost,
            next_obs=next_obs,
            terminal=o.terminal,
            done=o.done,
            A=o.A,
            b=o.b,
            guide_target=target,
        )
        return env, (ro, o)

    keys = (jax.random.split(k_roll, config.n_steps), jax.random.split(k_reset, config.n_steps))
    env, (ro, o) = lax.scan(rollout_step, c.env, keys)
    learner, step = updates.update(config, c.learner, ro, k_upd, *_bounds(task))
    stats = base.SafetyStats(
        steps=jnp.asarray(config.batch, jnp.int32),
        episodes=jnp.sum(ro.done),
        return_sum=jnp.sum(jnp.where(ro.done, o.ret, 0.0)),
        cost=jnp.sum(ro.cost),
        corrections=jnp.sum(o.corrected),
        infeasible=jnp.sum(o.infeasible),
        spi_sum=jnp.sum(o.score),
        spi_windows=jnp.sum(o.closes),
    )
    return _Carry(env, learner, c.step + config.batch), (stats, step)


def block(config: Config, task: SafeTask, c: _Carry, key: Array) -> tuple[_Carry, base.Block]:
    """``eval_every`` iterations, then a deterministic evaluation."""
    task = _checked(config, task)
    k_it, k_eval = jax.random.split(key)
    c, (per_iteration, steps) = lax.scan(
        lambda c, k: iteration(config, task, c, k), c, jax.random.split(k_it, config.eval_every)
    )
    ret, violation_rate = evaluate(config, task, c.learner, k_eval)
    ner = metrics.ner_affine(ret, task.r_low, task.r_high)
    safety_stats = jax.tree.map(jnp.sum, per_iteration)
    # an episode ends at its violation: the cost per episode is the violation rate
    evaluation = base.EvalStats(c.step, ner, ret, violation_rate, violation_rate)
    summary = updates.step_summary(steps, c.learner.kl_coef)
    return c, base.Block(evaluation, safety_stats, summary, updates.block_losses(steps))


def train(config: Config, task: SafeTask, key: Array) -> tuple[networks.Learner, base.Block]:
    """One run, :func:`init` then ``n_evals`` :func:`block` s: ``(final learner, Block [E])``."""
    keys = updates.block_keys(config, key)
    final, blocks = lax.scan(lambda c, k: block(config, task, c, k), init(config, task, key), keys)
    return final.learner, blocks
