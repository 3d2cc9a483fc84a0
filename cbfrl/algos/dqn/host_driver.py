"""The host driver of :mod:`cbfrl.algos.dqn` for a Gymnasium environment with a safety spec.

A :class:`~cbfrl.envs.gym_task.GymTask` steps on the host, so the run cannot be one jitted
``lax.scan`` as on the JAX-native tasks; what learns is still the learner's own code. Per env step:

1. the safe set A_s(s) from the spec's ``violation`` at the state (host);
2. :func:`learner.act` (jitted): ε-greedy on Q⁰ with the projection a⊥ onto A_s for the safe variants;
3. the env's step (host); its cost > 0 is a violation, which ends the episode as on the built-in
   tasks; the transition, with A_s(s') for the target's a⊥, goes into the replay buffer (numpy);

and every ``train_freq`` steps, ``gradient_steps`` minibatches drawn on the host go through one
jitted update (:func:`learner.td_target`, :func:`learner.loss_fn`, Adam). Random draws come from numpy
generators seeded by the block's key, so a run is reproducible on one machine. A run is
:func:`init` and ``n_evals`` blocks, checkpointed between blocks like every run; the carry holds
the networks, the optimiser and the buffer, and a resumed run restarts the episode under way
(a Gymnasium env's state is not arrays; :class:`~cbfrl.envs.gym_task.GymEnvs`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from cbfrl import metrics, nets
from cbfrl.algos import base
from cbfrl.algos.dqn import learner
from cbfrl.algos.dqn.config import Config
from cbfrl.envs.gym_task import GymEnvs, GymTask

Array = jax.Array


class Carry(NamedTuple):
    """The learner, its buffer and the env between blocks."""

    params: nets.Params
    target: nets.Params
    opt_state: Any
    buffer: learner.Transition
    size: np.ndarray
    step: np.ndarray
    obs: np.ndarray
    """The env's latest observation."""
    env: dict[str, np.ndarray]
    """The env's snapshot (:meth:`GymEnvs.snapshot`: its episode's token)."""
    t: np.ndarray
    ret: np.ndarray
    hold: learner.Hold


def _rng(key: Array) -> np.random.Generator:
    return np.random.default_rng(np.asarray(jax.random.key_data(key)))


def _check(config: Config, task: GymTask) -> None:
    if not task.discrete:
        raise ValueError(f"DQN needs discrete actions; task {task.env_id!r} has a Box input (train it with ppo)")
    if config.safe_set == "classifier":
        raise ValueError("safe_set='classifier' is for the built-in classic-control tasks; a GymTask uses its spec")
    if config.safe and task.spec.violation is None:
        raise ValueError(f"{config.variant} DQN needs the spec's violation; task {task.env_id!r} has none")


def init(config: Config, task: GymTask, key: Array) -> Carry:
    """Fresh networks, an empty buffer and a reset env (its seed from ``key``)."""
    _check(config, task)
    k_init, k_reset, _ = base.run_keys(key)
    env = task.make(1)
    n_a, obs_dim = env.n_actions, env.obs_dim
    params = jax.jit(nets.ensemble_init, static_argnums=(1, 2))(k_init, config.n_q, (obs_dim, *config.hidden, n_a))
    params = jax.tree.map(np.asarray, params)
    size = config.buffer_size
    buffer = learner.Transition(
        obs=np.zeros((size, obs_dim), np.float32),
        action=np.zeros((size,), np.int32),
        reward=np.zeros((size,), np.float32),
        next_obs=np.zeros((size, obs_dim), np.float32),
        terminal=np.zeros((size,), np.float32),
        next_safe=np.ones((size, n_a), bool),
        next_violation=np.zeros((size, n_a), np.float32),
    )
    obs = env.reset(0, int(_rng(k_reset).integers(0, 2**31 - 1)))
    opt_state = jax.tree.map(np.asarray, jax.jit(jax.vmap(learner.optimizer(config).init))(params))
    zero = np.zeros((), np.int32)
    return Carry(
        params=params,
        target=params,
        opt_state=opt_state,
        buffer=buffer,
        size=np.zeros((), np.int64),
        step=np.zeros((), np.int64),
        obs=obs,
        env=env.snapshot(0),
        t=zero,
        ret=np.zeros(()),
        hold=learner.Hold(zero, zero),
    )


def make_block(config: Config, task: GymTask) -> Callable[[Carry, Array], tuple[Carry, base.Block]]:
    """``block(carry, key) -> (carry, Block)``: ``eval_every`` env steps (an update every
    ``train_freq``), then ``eval_episodes`` greedy (projected) episodes."""
    _check(config, task)
    env, eval_env = task.make(1), task.make(1)
    n_a, horizon = env.n_actions, env.horizon
    optimizer = learner.optimizer(config)
    everything, nothing = np.ones(n_a, bool), np.zeros(n_a)

    @jax.jit
    def act(q_params, obs, safe, violation, step, u, hold):
        q0 = nets.mlp(q_params, obs)
        a, proposed, empty, hold = learner.act(config, q0, safe, violation, learner.epsilon(config, step), u, hold)
        return jnp.stack([a, proposed, empty.astype(jnp.int32), hold.action, hold.left])

    @jax.jit
    def update(params, target, opt_state, batch: learner.Transition, pairs):
        def one(c, xs):
            params, opt_state = c
            batch, pair = xs
            y = lax.stop_gradient(learner.td_target(config, params, target, batch, pair))
            loss, grads = jax.value_and_grad(learner.loss_fn)(params, y, batch)
            updates, opt_state = jax.vmap(optimizer.update)(grads, opt_state, params)
            return (jax.tree.map(lambda p, u: p + u, params, updates), opt_state), loss

        (params, opt_state), loss = lax.scan(one, (params, opt_state), (batch, pairs))
        return params, opt_state, jnp.sum(loss)

    def safe_set(e: GymEnvs) -> tuple[np.ndarray, np.ndarray]:
        if not config.safe:
            return everything, nothing
        v = e.violation(0)
        return v <= 0, v

    def q0(params) -> Any:
        return jax.tree.map(lambda x: x[0], params)

    def pairs(rng: np.random.Generator) -> np.ndarray:
        """The members whose min the target takes per gradient step (``ensemble_target="pair"``)."""
        shape = (config.gradient_steps,)
        if not config.paired:
            return np.zeros((*shape, 2), np.int32)
        first = rng.integers(0, config.ensemble, shape)
        return np.stack([first, (first + rng.integers(1, config.ensemble, shape)) % config.ensemble], -1).astype(
            np.int32
        )

    def evaluate(params, rng: np.random.Generator) -> tuple[float, float]:
        rets, violated = [], []
        q_params, no_hold = q0(params), learner.Hold(np.int32(0), np.int32(0))
        for seed in rng.integers(0, 2**31 - 1, config.eval_episodes):
            obs, ret, bad = eval_env.reset(0, int(seed)), 0.0, False
            for _ in range(horizon):
                safe, v = safe_set(eval_env)
                out = act(q_params, learner.view(config, obs, np), safe, v, 0, np.ones(3), no_hold)
                obs, r, terminated, cost = eval_env.step(0, int(out[0]))
                ret += r
                if cost > 0 or terminated:
                    bad = cost > 0
                    break
            rets.append(ret)
            violated.append(bad)
        return float(np.mean(rets)), float(np.mean(violated))

    def block(c: Carry, key: Array) -> tuple[Carry, base.Block]:
        rng = _rng(key)
        buffer = learner.Transition(*(np.array(x) for x in c.buffer))  # (a copy: the carry given stays as it was)
        params, target, opt_state = c.params, c.target, c.opt_state
        size, step, t, ret = int(c.size), int(c.step), int(c.t), float(c.ret)
        hold = learner.Hold(np.int32(c.hold.action), np.int32(c.hold.left))
        obs = env.restore(0, c.env)
        if obs is None:
            obs = np.asarray(c.obs, np.float32)
        else:  # the env could not be put back (a resumed run): its episode starts again
            t, ret, hold = 0, 0.0, learner.Hold(np.int32(0), np.int32(0))
        stats = dict(episodes=0, return_sum=0.0, cost=0, corrections=0, infeasible=0, spi_sum=0, spi_windows=0)
        safe, v = safe_set(env)
        q_params = q0(params)
        loss_sum, updates = 0.0, 0
        for _ in range(config.eval_every // config.train_freq):
            before = step
            for _ in range(config.train_freq):
                x = learner.view(config, obs, np)
                out = np.asarray(act(q_params, x, safe, v, step, rng.random(3), hold))
                a, proposed, empty = int(out[0]), int(out[1]), bool(out[2])
                hold = learner.Hold(np.int32(out[3]), np.int32(out[4]))
                obs, r, terminated, cost = env.step(0, a)
                violated = cost > 0
                next_safe, next_v = safe_set(env)
                t, ret = t + 1, ret + r
                terminal = terminated or violated
                done = terminal or t >= horizon
                i = step % config.buffer_size
                entry = (x, a, r, learner.view(config, obs, np), float(terminal), next_safe, next_v)
                for buf, value in zip(buffer, entry, strict=True):
                    buf[i] = value
                size, step = min(size + 1, config.buffer_size), step + 1
                closes, score, _ = metrics.spi_window(violated, t, done, xp=np)
                stats["cost"] += int(violated)
                stats["corrections"] += int(a != proposed)
                stats["infeasible"] += int(empty)
                stats["spi_sum"] += int(score)
                stats["spi_windows"] += int(closes)
                if done:
                    stats["episodes"] += 1
                    stats["return_sum"] += ret
                    obs, t, ret = env.reset(0, int(rng.integers(0, 2**31 - 1))), 0, 0.0
                    hold = learner.Hold(np.int32(0), np.int32(0))
                    next_safe, next_v = safe_set(env)
                safe, v = next_safe, next_v
            # the minibatches are drawn whether or not learning has started, as the JAX driver's
            idx = rng.integers(0, max(size, 1), (config.gradient_steps, config.batch_size))
            pair = pairs(rng)
            if step >= config.learning_starts:
                batch = learner.Transition(*(buf[idx] for buf in buffer))
                params, opt_state, loss = update(params, target, opt_state, batch, pair)
                loss_sum, updates = loss_sum + loss, updates + config.gradient_steps
                q_params = q0(params)
            if step // config.target_update > before // config.target_update:
                target = params
        mean_ret, violation_rate = evaluate(params, rng)
        ner = metrics.ner_affine(mean_ret, task.r_low, task.r_high)
        carry = Carry(
            params=jax.tree.map(np.asarray, params),
            target=jax.tree.map(np.asarray, target),
            opt_state=jax.tree.map(np.asarray, opt_state),
            buffer=buffer,
            size=np.asarray(size, np.int64),
            step=np.asarray(step, np.int64),
            obs=obs,
            env=env.snapshot(0),
            t=np.asarray(t, np.int32),
            ret=np.asarray(ret),
            hold=learner.Hold(np.asarray(hold.action, np.int32), np.asarray(hold.left, np.int32)),
        )
        evaluation = base.EvalStats(*map(np.asarray, (step, ner, mean_ret, violation_rate, violation_rate)))
        counters = {name: np.asarray(value) for name, value in stats.items()}
        safety = base.SafetyStats(steps=np.asarray(config.eval_every), **counters)
        losses = jax.tree.map(np.asarray, learner.block_losses(jnp.asarray(loss_sum), jnp.asarray(updates)))
        return carry, base.Block(evaluation, safety, (), losses)

    return block
