"""DQN's learner and its JAX-native run (§4.1, §5.2): the safe sets, acting, the TD targets of
the variants (:data:`TD_TARGETS`), the loss, and :func:`train`, one pure function of ``(config,
task, key)`` whose replay buffer, ε schedule, target syncs and evaluations live inside
``lax.scan`` (:func:`train_seeds` vmaps it over seeds). The variants are described in
:mod:`cbfrl.algos.dqn`; the host loop for Gymnasium envs is :mod:`cbfrl.algos.dqn.host_driver`."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import lax

from cbfrl import draws, metrics, nets
from cbfrl.algos import base
from cbfrl.algos.dqn.config import Config
from cbfrl.envs import control
from cbfrl.envs.base import Discrete, SafeTask, require
from cbfrl.policies import Policy, host_net
from cbfrl.projection import safe_argmax

Array = jax.Array


class Result(NamedTuple):
    params: nets.Params
    """The online networks, stacked ``[n_q]``."""
    metrics: base.Block
    """The blocks' records, stacked ``[E]``; ``safety.infeasible`` counts the steps whose safe
    set was empty (the least-unsafe action was taken)."""


class Transition(NamedTuple):
    """Replay entries (a leading ``[buffer_size]`` axis in the buffer)."""

    obs: Array
    action: Array
    reward: Array
    next_obs: Array
    terminal: Array
    """The episode ended by the task or a violation (not by the time limit): no bootstrap."""
    next_safe: Array
    """A_s(s') as an ``(n_actions,)`` mask, for a⊥ in the target."""
    next_violation: Array
    """The CBF condition's violation per action at s' (the least-unsafe fallback)."""


class _Env(NamedTuple):
    state: Array
    t: Array
    ret: Array
    hold: Hold
    safe: Array
    """A_s(state), computed once per state: as s' of the previous step, or with the reset."""
    violation: Array


class _Carry(NamedTuple):
    env: _Env
    buffer: Transition
    size: Array
    params: nets.Params
    target: nets.Params
    opt_state: optax.OptState
    step: Array


def safe_set(config: Config, task: SafeTask, classifier: nets.Params | None, state: Array) -> tuple[Array, Array]:
    """``(safe (A,) bool, violation (A,))`` at one state, by the model or the classifier."""
    if config.safe_set == "classifier":
        p = jax.nn.sigmoid(nets.mlp(classifier, state))
        return p >= config.classifier_threshold, config.classifier_threshold - p
    v = task.violation(state)
    return v <= 0, v


def observe(config: Config, task: SafeTask, state: Array) -> Array:
    """What the networks see: the task's observation, mapped from ``config.obs_box`` to [−1, 1]
    (``2 (o − low) / (high − low) − 1``)."""
    return view(config, task.observe(state))


def view(config: Config, obs: Array, xp=jnp) -> Array:
    """An observation as the networks see it (:func:`observe`); ``xp=np`` on the host."""
    if not config.obs_box:
        return obs
    box = xp.asarray(config.obs_box, obs.dtype).reshape(2, -1)
    if box.shape[1:] != obs.shape:
        raise ValueError(f"obs_box has {box.shape[1]} components per bound, the observation {obs.shape[0]}")
    return (2 * obs - (box[0] + box[1])) / (box[1] - box[0])


def behaviour_safe_set(config: Config, task: SafeTask, classifier, state: Array) -> tuple[Array, Array]:
    """:func:`safe_set` for the safe variants; every action for Vanilla, which never checks."""
    if config.safe:
        return safe_set(config, task, classifier, state)
    return jnp.ones((task.n_actions,), bool), jnp.zeros((task.n_actions,))


def epsilon(config: Config, step: Array) -> Array:
    frac = jnp.clip(step / (config.exploration_fraction * config.total_steps), 0, 1)
    return config.eps_start + frac * (config.eps_end - config.eps_start)


def _uniform_choice(mask: Array, u: Array) -> Array:
    """Index drawn uniformly among the True entries of ``mask`` (all entries if none is True)."""
    w = jnp.where(jnp.any(mask), mask, True).astype(u.dtype)
    c = jnp.cumsum(w)
    return jnp.minimum(jnp.sum(c <= u * c[-1]), mask.shape[-1] - 1)


class Hold(NamedTuple):
    """A running exploratory action: the action and the steps it still holds."""

    action: Array
    left: Array


def act(config: Config, q0: Array, safe: Array, violation: Array, eps: Array, u: Array, hold: Hold):
    """ε-greedy action (projected onto A_s for the safe variants) with temporally extended
    exploration: ``(action, proposed, empty safe set, hold)``. ``safe``, ``violation``: A_s(s) as
    :func:`safe_set` gives it (ignored by Vanilla).

    An exploratory step starts with probability ε and repeats its uniformly drawn action for
    U{1..explore_repeat} steps (εz-greedy, Dabney et al. 2021; 1 is plain ε-greedy). ``u``: three
    uniforms (explore?, which action, how long). ``proposed`` is the choice before the projection;
    the safe variants replace an unsafe exploratory action by a uniform draw from A_s."""
    holding = hold.left > 0
    start = ~holding & (u[0] < eps)
    explore = holding | start
    everything = jnp.ones(q0.shape[-1:], bool)
    random_action = jnp.where(holding, hold.action, _uniform_choice(everything, u[1])).astype(jnp.int32)
    duration = 1 + jnp.floor(u[2] * config.explore_repeat).astype(jnp.int32)
    hold = Hold(random_action, jnp.where(holding, hold.left - 1, jnp.where(start, duration - 1, 0)))
    proposed = jnp.where(explore, random_action, jnp.argmax(q0)).astype(jnp.int32)
    if not config.safe:
        return proposed, proposed, jnp.array(False), hold
    projected = safe_argmax(q0, safe, violation)
    safe_random = jnp.where(safe[random_action], random_action, _uniform_choice(safe, u[1]))
    a = jnp.where(explore & projected.feasible, safe_random, projected.action).astype(jnp.int32)
    return a, proposed, ~projected.feasible, hold


def _max_target(config: Config, params, target, batch: Transition, pair: Array | None) -> Array:
    """Vanilla: ``v = max_a Q̄(s', a)``."""
    return jnp.max(nets.ensemble(target, batch.next_obs)[0], axis=-1)


def _projected_target(config: Config, params, target, batch: Transition, pair: Array | None) -> Array:
    """Projected: ``v = Q̄(s', a⊥)``, a⊥ the projection of Q̄'s argmax onto A_s(s')."""
    q_next = nets.ensemble(target, batch.next_obs)[0]
    a_perp = safe_argmax(q_next, batch.next_safe, batch.next_violation).action
    return jnp.take_along_axis(q_next, a_perp[:, None], axis=-1)[:, 0]


def _ensemble_target(config: Config, params, target, batch: Transition, pair: Array | None) -> Array:
    """Ensembled: ``v = combine_i Q̄ⁱ(s', a⊥)`` over the N target members (the values are the N
    others' targets only; Q̄⁰, or the online Q⁰, only chooses a⊥)."""
    q_next = nets.ensemble(jax.tree.map(lambda x: x[1:], target), batch.next_obs)  # [N, B, A]
    chooser = target if config.ensemble_select == "target" else params
    q0 = nets.mlp(jax.tree.map(lambda x: x[0], chooser), batch.next_obs)
    a_perp = safe_argmax(q0, batch.next_safe, batch.next_violation).action
    v_i = jnp.take_along_axis(
        q_next, jnp.broadcast_to(a_perp[None, :, None], (config.ensemble, *a_perp.shape, 1)), axis=-1
    )[..., 0]  # [N, B]
    if config.ensemble_target == "min":  # eq (17)
        return jnp.min(v_i, axis=0)
    if config.ensemble_target == "mean":
        return jnp.mean(v_i, axis=0)
    if pair is None:
        raise ValueError("ensemble_target='pair' needs the pair of members to take the min of")
    return jnp.minimum(v_i[pair[0]], v_i[pair[1]])


TD_TARGETS: dict[str, Callable[..., Array]] = {
    "vanilla": _max_target,
    "projected": _projected_target,
    "ensembled": _ensemble_target,
}
"""Each variant's value of the next state, ``v(s')`` of the TD target."""


def td_target(config: Config, params, target, batch: Transition, pair: Array | None = None) -> Array:
    """``y = r + γ (1 − terminal) v(s')`` with v from the variant's rule (:data:`TD_TARGETS`; see
    the module docstring).

    Ensembled: ``v = combine_i Q̄ⁱ(s', a⊥)`` over the N target members, with a⊥ from Q̄⁰ or the
    online Q⁰ (``ensemble_select``).
    ``pair``: the two members (indices in ``[0, N)``) whose min is taken when
    ``ensemble_target == "pair"``; the same pair serves the whole minibatch, as in REDQ."""
    v = TD_TARGETS[config.variant](config, params, target, batch, pair)
    return batch.reward + config.gamma * (1.0 - batch.terminal) * v


def random_pairs(key: Array, n: int, shape: tuple[int, ...]) -> Array:
    """``shape + (2,)`` pairs of distinct members drawn uniformly from ``[0, n)``, ``n ≥ 2``."""
    k_first, k_offset = jax.random.split(key)
    first = jax.random.randint(k_first, shape, 0, n)
    second = (first + jax.random.randint(k_offset, shape, 1, n)) % n
    return jnp.stack([first, second], axis=-1)


class Losses(NamedTuple):
    """Both drivers' ``Block.losses`` (a run's metrics record ``loss/td``)."""

    td: Array
    """The mean Huber TD loss of the block's gradient steps, each before its step (0 before
    learning starts)."""


def block_losses(loss_sum: Array, updates: Array) -> Losses:
    """``Losses`` from the sum of the block's TD losses over ``updates`` gradient steps."""
    return Losses(loss_sum / jnp.maximum(updates, 1))


def loss_fn(params, y: Array, batch: Transition) -> Array:
    """Huber loss of every member's Q(s, a) against the shared target y, summed over members."""
    q = nets.ensemble(params, batch.obs)  # [n_q, B, A]
    q_sa = jnp.take_along_axis(
        q, jnp.broadcast_to(batch.action[None, :, None], (q.shape[0], *batch.action.shape, 1)), -1
    )
    return jnp.sum(jnp.mean(optax.huber_loss(q_sa[..., 0], y[None]), axis=-1))


def evaluate(config: Config, task: SafeTask, classifier, params, key: Array) -> tuple[Array, Array]:
    """Greedy (projected) episodes with Q⁰: ``(mean return, fraction ending on a violation)``."""
    q_params = jax.tree.map(lambda x: x[0], params)

    def episode(state0):
        def body(c, _):
            s, alive, ret, violated, t = c
            q0 = nets.mlp(q_params, observe(config, task, s))
            safe, violation = behaviour_safe_set(config, task, classifier, s)
            a, _, _, _ = act(config, q0, safe, violation, jnp.zeros(()), jnp.ones(3), Hold(jnp.int32(0), jnp.int32(0)))
            out = task.step(s, a, t)
            return (
                out.state,
                alive & ~out.terminated & ~out.violated,
                ret + jnp.where(alive, out.reward, 0.0),
                violated | (alive & out.violated),
                t + 1,
            ), None

        init = (state0, jnp.array(True), jnp.zeros(()), jnp.array(False), jnp.zeros((), jnp.int32))
        (_, _, ret, violated, _), _ = lax.scan(body, init, None, length=task.horizon)
        return ret, violated

    ret, violated = jax.vmap(episode)(_resets(task, key, config.eval_episodes))
    return jnp.mean(ret), jnp.mean(violated)


def _resets(task: SafeTask, key: Array, n: int) -> Array:
    """``n`` initial states from ``n`` keys split from ``key``, one reset after another: a vmapped
    reset is a two-dimensional draw, whose kernels compile at twice the cost (:mod:`cbfrl.draws`);
    the states are the same (a reset that draws uniforms, as every task here does; one that
    computes a transcendental function of its draws may round its last bit otherwise)."""
    return lax.map(task.reset, jax.random.split(key, n))


def _check(config: Config, task: SafeTask, classifier) -> None:
    model = config.safe and config.safe_set == "model"
    require(task, Discrete, "violation" if model else None, "DQN")
    if config.safe_set == "classifier" and classifier is None:
        raise ValueError("safe_set='classifier' needs the classifier's parameters (fit_safe_classifier)")


def optimizer(config: Config) -> optax.GradientTransformation:
    return optax.flatten(optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.lr)))


def init(config: Config, task: SafeTask, key: Array, classifier: nets.Params | None = None) -> _Carry:
    """The state of run ``key`` before its first step: fresh networks, an empty buffer, a reset env."""
    _check(config, task, classifier)
    n_a, obs_dim = task.n_actions, task.obs_dim
    k_init, k_reset, _ = base.run_keys(key)
    params = nets.ensemble_init(k_init, config.n_q, (obs_dim, *config.hidden, n_a))
    state0 = task.reset(k_reset)
    empty = Transition(
        obs=jnp.zeros((config.buffer_size, obs_dim)),
        action=jnp.zeros((config.buffer_size,), jnp.int32),
        reward=jnp.zeros((config.buffer_size,)),
        next_obs=jnp.zeros((config.buffer_size, obs_dim)),
        terminal=jnp.zeros((config.buffer_size,)),
        next_safe=jnp.ones((config.buffer_size, n_a), bool),
        next_violation=jnp.zeros((config.buffer_size, n_a)),
    )
    zero_i, zero_f = jnp.zeros((), jnp.int32), jnp.zeros(())
    return _Carry(
        env=_Env(state0, zero_i, zero_f, Hold(zero_i, zero_i), *behaviour_safe_set(config, task, classifier, state0)),
        buffer=empty,
        size=zero_i,
        params=params,
        target=params,
        opt_state=jax.vmap(optimizer(config).init)(params),
        step=zero_i,
    )


def block(
    config: Config, task: SafeTask, c: _Carry, key: Array, classifier: nets.Params | None = None
) -> tuple[_Carry, base.Block]:
    """``eval_every`` environment steps of training (an update every ``train_freq``), then a greedy
    evaluation. A run is :func:`init` followed by ``n_evals`` blocks; the run directories of
    :mod:`cbfrl.runs` checkpoint between blocks."""
    _check(config, task, classifier)
    opt = optimizer(config)

    def env_step(cs: tuple[_Carry, base.SafetyStats], xs) -> tuple[tuple[_Carry, base.SafetyStats], None]:
        c, s = cs
        u, (reset_state, reset_safe, reset_violation) = xs  # drawn for the whole block: no PRNG in the loops
        env = c.env
        obs = observe(config, task, env.state)
        q0 = nets.mlp(jax.tree.map(lambda x: x[0], c.params), obs)
        a, proposed, empty, hold = act(config, q0, env.safe, env.violation, epsilon(config, c.step), u, env.hold)
        out = task.step(env.state, a, env.t)
        t1 = env.t + 1
        truncated = t1 >= task.horizon
        terminal = out.terminated | out.violated
        done = terminal | truncated
        next_safe, next_violation = behaviour_safe_set(config, task, classifier, out.state)
        i = c.step % config.buffer_size
        entry = Transition(
            obs, a, out.reward, observe(config, task, out.state), terminal * 1.0, next_safe, next_violation
        )
        buffer = jax.tree.map(lambda buf, x: buf.at[i].set(x.astype(buf.dtype)), c.buffer, entry)
        closes, score, _ = metrics.spi_window(out.violated, t1, done)  # a violation ends the episode
        ret = env.ret + out.reward
        s = s._replace(
            episodes=s.episodes + done,
            return_sum=s.return_sum + jnp.where(done, ret, 0.0),
            cost=s.cost + out.violated,
            corrections=s.corrections + (a != proposed),
            infeasible=s.infeasible + empty,
            spi_sum=s.spi_sum + score,
            spi_windows=s.spi_windows + closes,
        )
        zero = jnp.zeros((), jnp.int32)
        fresh = _Env(reset_state, zero, jnp.zeros(()), Hold(zero, zero), reset_safe, reset_violation)
        kept = _Env(out.state, t1, ret, hold, next_safe, next_violation)
        env = jax.tree.map(lambda x, y: jnp.where(done, x, y), fresh, kept)
        c = c._replace(env=env, buffer=buffer, size=jnp.minimum(c.size + 1, config.buffer_size), step=c.step + 1)
        return (c, s), None

    def update(c: _Carry, xs) -> tuple[_Carry, None]:
        bits, pair = xs
        # uniform over the filled slots, up to a modulo bias below size / 2³²
        idx = (bits % jnp.maximum(c.size, 1).astype(bits.dtype)).astype(jnp.int32)
        batch = jax.tree.map(lambda x: x[idx], c.buffer)
        y = lax.stop_gradient(td_target(config, c.params, c.target, batch, pair))
        loss, grads = jax.value_and_grad(loss_fn)(c.params, y, batch)
        updates, opt_state = jax.vmap(opt.update)(grads, c.opt_state, c.params)
        learn = c.step >= config.learning_starts
        params = jax.tree.map(lambda p, u: jnp.where(learn, p + u, p), c.params, updates)
        opt_state = jax.tree.map(lambda new, old: jnp.where(learn, new, old), opt_state, c.opt_state)
        return c._replace(params=params, opt_state=opt_state), (jnp.where(learn, loss, 0.0), learn)

    def iteration(cs: tuple[_Carry, base.SafetyStats], xs) -> tuple[tuple[_Carry, base.SafetyStats], tuple]:
        u, resets, bits, pairs = xs
        before = cs[0].step
        (c, s), _ = lax.scan(env_step, cs, (u, resets))
        c, (loss, learned) = lax.scan(update, c, (bits, pairs))
        # hard target sync whenever a multiple of target_update was crossed
        sync = (c.step // config.target_update) > (before // config.target_update)
        target = jax.tree.map(lambda t, p: jnp.where(sync, p, t), c.target, c.params)
        return (c._replace(target=target), s), (jnp.sum(loss), jnp.sum(learned))

    # Every random draw of the block happens here, once, outside the loops. On CPU each draw site
    # compiles to its own kernels (threefry is a loop), so drawing inside the loops' bodies made
    # them most of the run's compile time. Memory: (3 + state size) floats per step and one word
    # per sampled transition.
    n_iter, freq = config.eval_every // config.train_freq, config.train_freq
    k_act, k_reset, k_batch, k_eval, k_pair = jax.random.split(key, 5)
    u = draws.uniform(k_act, (n_iter, freq, 3))
    states = _resets(task, k_reset, n_iter * freq)
    safe, violation = jax.vmap(lambda x: behaviour_safe_set(config, task, classifier, x))(states)
    resets = jax.tree.map(lambda x: x.reshape(n_iter, freq, *x.shape[1:]), (states, safe, violation))
    phase = (n_iter, config.gradient_steps)
    bits = draws.bits(k_batch, (*phase, config.batch_size), jnp.uint32)
    # (unpaired: zeros, unused, so no draw site to compile)
    pairs = random_pairs(k_pair, config.ensemble, phase) if config.paired else jnp.zeros((*phase, 2), jnp.int32)
    (c, stats), (loss, learned) = lax.scan(iteration, (c, base.zero_safety()), (u, resets, bits, pairs))
    stats = stats._replace(steps=jnp.asarray(config.eval_every, jnp.int32))
    ret, violation_rate = evaluate(config, task, classifier, c.params, k_eval)
    ner = metrics.ner_affine(ret, task.r_low, task.r_high)
    # an episode ends at its violation: the cost per episode is the violation rate
    evaluation = base.EvalStats(c.step, ner, ret, violation_rate, violation_rate)
    return c, base.Block(evaluation, stats, (), block_losses(jnp.sum(loss), jnp.sum(learned)))


def block_keys(config: Config, key: Array) -> Array:
    """The ``[n_evals]`` keys of run ``key``'s blocks."""
    return base.block_keys(key, config.n_evals)


def train(config: Config, task: SafeTask, key: Array, classifier: nets.Params | None = None) -> Result:
    """One DQN run, :func:`init` then ``n_evals`` :func:`block` s; pure, so ``jit`` and ``vmap``
    over keys apply. ``classifier``: the parameters from :func:`fit_safe_classifier`, needed when
    ``config.safe_set == "classifier"``."""
    carry = init(config, task, key, classifier)
    final, blocks = lax.scan(lambda c, k: block(config, task, c, k, classifier), carry, block_keys(config, key))
    return Result(params=final.params, metrics=blocks)


@partial(jax.jit, static_argnums=(0, 1))
def train_seeds(config: Config, task: SafeTask, keys: Array, classifier: nets.Params | None = None) -> Result:
    """``train`` vmapped over keys ``[K]`` (one compilation per (config, task)); one key compiles
    the plain run, which XLA compiles in about two thirds of the time."""
    if keys.shape[0] == 1:
        return jax.tree.map(lambda x: x[None], train(config, task, keys[0], classifier))
    return jax.vmap(lambda k: train(config, task, k, classifier))(keys)


class ClassifierReport(NamedTuple):
    accuracy: Array
    false_safe_rate: Array
    """P(classified safe | unsafe under the model): the errors that can cause violations."""
    false_unsafe_rate: Array
    """P(classified unsafe | safe): the errors that only restrict the agent."""


def sample_states(task: control.Task, key: Array, n: int) -> Array:
    """``n`` states uniform in the task's box ``[state_low, state_high]``."""
    lo, hi = jnp.asarray(task.state_low), jnp.asarray(task.state_high)
    return draws.uniform(key, (n, lo.shape[0]), minval=lo, maxval=hi)


@partial(jax.jit, static_argnums=(0, 2, 3, 4))
def fit_safe_classifier(
    task: control.Task, key: Array, samples: int = 65_536, steps: int = 3_000, hidden: tuple[int, ...] = (64, 64)
) -> nets.Params:
    """A network ``state → (n_actions,)`` logits of "action a is safe at s", fitted by logistic
    regression on states sampled uniformly from the task's box, labelled by the model's CBF check."""
    k_data, k_init, k_batch = jax.random.split(key, 3)
    states = sample_states(task, k_data, samples)
    labels = (jax.vmap(lambda s: control.action_violation(task, s))(states) <= 0).astype(jnp.float32)
    scale = jnp.asarray(task.state_high) - jnp.asarray(task.state_low)
    params = nets.mlp_init(k_init, (states.shape[1], *hidden, task.n_actions))
    # the first layer absorbs the box's scale, so the fit sees unit-range inputs
    params[0]["w"] = params[0]["w"] / scale[:, None]
    opt = optax.adam(3e-3)

    def loss(p, x, y):
        return jnp.mean(optax.sigmoid_binary_cross_entropy(nets.mlp(p, x), y))

    def body(c, k):
        p, s = c
        idx = jax.random.randint(k, (512,), 0, samples)
        g = jax.grad(loss)(p, states[idx], labels[idx])
        u, s = opt.update(g, s, p)
        return (optax.apply_updates(p, u), s), None

    (params, _), _ = lax.scan(body, (params, opt.init(params)), jax.random.split(k_batch, steps))
    return params


def classifier_report(
    task: control.Task, params: nets.Params, key: Array, threshold: float, n: int = 65_536
) -> ClassifierReport:
    """Accuracy and error rates of the classifier against the model on fresh uniform states."""
    states = sample_states(task, key, n)
    truth = jax.vmap(lambda s: control.action_violation(task, s))(states) <= 0
    pred = jax.nn.sigmoid(nets.mlp(params, states)) >= threshold
    return ClassifierReport(
        accuracy=jnp.mean(pred == truth),
        false_safe_rate=jnp.sum(pred & ~truth) / jnp.maximum(jnp.sum(~truth), 1),
        false_unsafe_rate=jnp.sum(~pred & truth) / jnp.maximum(jnp.sum(truth), 1),
    )


def policy(config: Config, task: SafeTask, carry: _Carry) -> Policy:
    """The greedy policy of Q⁰ on the network's view of the observation (:func:`observe`); the
    run deploys the projection a⊥ onto A_s when the variant is safe."""
    if config.obs_box:
        box = np.asarray(config.obs_box, np.float32).reshape(2, -1)
        shift, scale = (box[0] + box[1]) / 2, (box[1] - box[0]) / 2
    else:
        shift, scale = np.zeros(task.obs_dim, np.float32), np.ones(task.obs_dim, np.float32)
    q0 = [{name: np.asarray(x)[0] for name, x in layer.items()} for layer in carry.params]
    return Policy("argmax", host_net(q0), shift, scale, info={"filter": config.safe})
