"""Policy optimization on JAX-native tasks: Penalized-PO and Projected-PO, optionally behind the
CBF shield (§4.2, §5.3).

* **Penalized-PO** (DESIGN.md §2): PPO with the adaptive KL penalty (Schulman et al. 2017, §4)
  on the learning reward ``r − λ·c``, c = 1 on a violation. Each iteration collects
  ``n_steps × n_envs`` transitions with the Gaussian policy, estimates advantages by GAE(γ, λ_GAE),
  and takes ``epochs × minibatches`` Adam steps on
  ``−E[ρ Â] + β E[KL(π_old ‖ π)] + c_v E[(V − R̂)²] − c_H E[H(π)]``, ρ = π/π_old; β doubles when the
  iteration's KL exceeds 1.5 × kl_target and halves below kl_target / 1.5.
* **Projected-PO**: the policy moves by the two-step update of eq (7)-(8) in closed form (36)
  (:func:`projected_policy_step`, :func:`cbfrl.safety.projected_step`): the natural-gradient
  reward step to the trust region δ, then the KL projection onto the linearised expected CBF
  condition of the policy's mean input. The value network is fitted by Adam as in PPO; the
  learning reward is r (no penalty).
* **Shield** (``shield=True``, any variant): the executed input is the projection of the policy's
  onto the CBF rows of the nominal model at the state (:func:`cbfrl.envs.control.cbf_rows`,
  :func:`cbfrl.project`), within the input bounds; the ratio is computed on the policy's own
  sample (the shield is a deterministic map of it and the state).

The policy is ``N(μθ(s), diag σ²)`` with a state-independent log σ, on observations normalised by
running statistics; the value function is a separate MLP. A run is :func:`init` and ``n_evals``
:func:`block` s (each ``eval_every`` iterations and a deterministic evaluation), and :func:`train`
their ``lax.scan``: one pure function of ``(config, task, key)``, vmapped over seeds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import jax
import jax.flatten_util
import jax.numpy as jnp
import optax
from jax import lax

from cbfrl import metrics, nets, safety
from cbfrl.envs import control
from cbfrl.projection import project

Array = jax.Array
SPI_WINDOW = 100


@dataclass(frozen=True)
class Config:
    """PPO on a :class:`~cbfrl.envs.control.Task` with its continuous input."""

    variant: Literal["penalized", "projected"] = "penalized"
    """Safety treatment in the update: the reward penalty (Penalized-PO) or the policy-parameter
    projection of eq (7)-(8), (36) (Projected-PO)."""
    shield: bool = False
    """Project every executed input onto the CBF-safe interval of the nominal model."""
    shield_margin: float = 1e-4
    """The shield's rows are tightened by this much (in units of h): float32 rounding in the
    dynamics would otherwise let an input on the boundary land just outside."""
    penalty: float = 1.0
    """λ in the learning reward r − λ·cost."""
    iterations: int = 50
    """Policy iterations (each n_steps × n_envs environment steps)."""
    n_envs: int = 8
    n_steps: int = 128
    """Rollout length per env and iteration."""
    epochs: int = 10
    minibatches: int = 4
    lr: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    kl_target: float = 0.01
    kl_coef: float = 1.0
    """Initial β of the adaptive KL penalty."""
    kl_coef_min: float = 0.05
    """β never falls below this: with β near zero the penalized objective has no trust region
    left, and one update can move the policy arbitrarily far (measured: KL ≈ 4.6 after β ≈ 1e-3)."""
    value_coef: float = 0.5
    entropy_coef: float = 0.0
    max_grad_norm: float = 0.5
    hidden: tuple[int, ...] = (64, 64)
    log_std_init: float = -0.5
    eval_every: int = 5
    """Iterations between deterministic evaluations."""
    eval_episodes: int = 5
    delta: float = 0.01
    """Projected-PO: the trust region δ of the reward step (7) (a mean KL)."""
    cg_iters: int = 10
    """Projected-PO: conjugate-gradient steps per H⁻¹v."""
    cg_damping: float = 0.1
    """Projected-PO: H = Fisher + damping·I."""
    constraint_value: bool = False
    """Projected-PO: keep the condition's current value c in the linearised constraint (PCPO's
    form); False is the paper's eq (36) (c = 0)."""
    metric: Literal["kl", "l2"] = "kl"
    """Projected-PO: the norm of the projection step (8)."""

    def __post_init__(self):
        checks = {
            "penalty": self.penalty >= 0,
            "shield_margin": self.shield_margin >= 0,
            "iterations": self.iterations >= self.eval_every >= 1,
            "n_envs": self.n_envs >= 1,
            "n_steps": self.n_steps >= 1,
            "epochs": self.epochs >= 1,
            "minibatches": self.minibatches >= 1 and (self.n_envs * self.n_steps) % self.minibatches == 0,
            "lr": self.lr > 0,
            "gamma": 0 <= self.gamma < 1,
            "gae_lambda": 0 <= self.gae_lambda <= 1,
            "kl_target": self.kl_target > 0,
            "kl_coef": self.kl_coef >= self.kl_coef_min >= 0,
            "value_coef": self.value_coef >= 0,
            "entropy_coef": self.entropy_coef >= 0,
            "max_grad_norm": self.max_grad_norm > 0,
            "hidden": len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden),
            "eval_episodes": self.eval_episodes >= 1,
            "delta": self.delta > 0,
            "cg_iters": self.cg_iters >= 1,
            "cg_damping": self.cg_damping >= 0,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid Config field(s) {bad}: {self}")
        if self.variant not in ("penalized", "projected"):
            raise ValueError(f"variant must be penalized or projected, got {self.variant!r}")
        if self.metric not in ("kl", "l2"):
            raise ValueError(f"metric must be kl or l2, got {self.metric!r}")

    @property
    def n_evals(self) -> int:
        return self.iterations // self.eval_every

    @property
    def batch(self) -> int:
        return self.n_envs * self.n_steps


class Normalizer(NamedTuple):
    """Running mean and variance of observations (parallel Welford merge per rollout)."""

    count: Array
    mean: Array
    var: Array


def normalize(n: Normalizer, obs: Array) -> Array:
    return jnp.clip((obs - n.mean) / jnp.sqrt(n.var + 1e-8), -10.0, 10.0)


def update_normalizer(n: Normalizer, obs: Array) -> Normalizer:
    """Merge the statistics of a batch ``obs: (B, d)``."""
    b = obs.shape[0]
    mean, var = jnp.mean(obs, axis=0), jnp.var(obs, axis=0)
    total = n.count + b
    delta = mean - n.mean
    m2 = n.var * n.count + var * b + delta**2 * n.count * b / total
    return Normalizer(total, n.mean + delta * b / total, m2 / total)


class Params(NamedTuple):
    policy: nets.Params
    log_std: Array
    value: nets.Params


def log_prob(mean: Array, log_std: Array, a: Array) -> Array:
    """log N(a; mean, diag exp(2 log_std)), summed over the action axis."""
    z = (a - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


def gaussian_kl(mean_p: Array, log_std_p: Array, mean_q: Array, log_std_q: Array) -> Array:
    """KL(N_p ‖ N_q) of diagonal Gaussians, summed over the action axis."""
    var_p, var_q = jnp.exp(2 * log_std_p), jnp.exp(2 * log_std_q)
    return jnp.sum(log_std_q - log_std_p + (var_p + (mean_p - mean_q) ** 2) / (2 * var_q) - 0.5, axis=-1)


def gae(rewards: Array, values: Array, next_values: Array, terminal: Array, done: Array, gamma, lam) -> Array:
    """Generalised advantage estimates over a ``[T, E]`` rollout: ``δ_t = r_t + γ V(s'_t)(1 −
    terminal_t) − V(s_t)`` and ``Â_t = δ_t + γλ (1 − done_t) Â_{t+1}`` (a time-limit end bootstraps
    but does not carry the next episode's advantages back)."""
    deltas = rewards + gamma * next_values * (1.0 - terminal) - values

    def back(adv, x):
        delta, d = x
        adv = delta + gamma * lam * (1.0 - d) * adv
        return adv, adv

    _, adv = lax.scan(back, jnp.zeros_like(deltas[0]), (deltas, done), reverse=True)
    return adv


def shielded_input(task: control.Task, state: Array, u: Array, margin: float = 0.0) -> tuple[Array, Array]:
    """``(u_safe, feasible)``: u projected onto the CBF rows of the nominal model, tightened by
    ``margin``, within the bounds."""
    lo, hi = control.input_bounds(task)
    A, b = control.cbf_rows(task, state, jnp.clip(u[0], lo, hi))
    res = project(u, A, b - margin, lo, hi)
    return res.u, res.feasible


class _Env(NamedTuple):
    state: Array
    t: Array
    ret: Array


class _Carry(NamedTuple):
    env: _Env
    """``[n_envs]`` environments."""
    params: Params
    opt_state: optax.OptState
    normalizer: Normalizer
    kl_coef: Array
    step: Array


class Block(NamedTuple):
    """What one evaluation block reports."""

    eval_step: Array
    ner: Array
    eval_return: Array
    eval_violation_rate: Array
    episodes: Array
    return_sum: Array
    cost: Array
    corrections: Array
    """Steps on which the shield changed the input."""
    infeasible: Array
    """Steps whose shield QP was infeasible (the least-violation input was executed)."""
    spi_sum: Array
    spi_windows: Array
    """SPI = spi_sum / spi_windows over 100-step windows of the training episodes (as in DQN)."""
    kl: Array
    """Mean KL(π_old ‖ π) of the block's last update."""
    kl_coef: Array


def _optimizer(config: Config) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.lr))


def init(config: Config, task: control.Task, key: Array) -> _Carry:
    """Fresh networks, an optimizer, a unit normaliser and ``n_envs`` reset environments."""
    k_pi, k_v, k_reset, _ = jax.random.split(key, 4)
    obs_dim, act_dim = task.obs_dim, 1
    params = Params(
        policy=nets.mlp_init(k_pi, (obs_dim, *config.hidden, act_dim)),
        log_std=jnp.full((act_dim,), config.log_std_init),
        value=nets.mlp_init(k_v, (obs_dim, *config.hidden, 1)),
    )
    # the policy's last layer starts small, so the first actions are near zero (a common choice)
    params.policy[-1]["w"] = params.policy[-1]["w"] * 0.01
    states = jax.vmap(task.reset)(jax.random.split(k_reset, config.n_envs))
    zero = jnp.zeros((config.n_envs,))
    env = _Env(states, jnp.zeros((config.n_envs,), jnp.int32), zero)
    normalizer = Normalizer(jnp.asarray(1e-4), jnp.zeros((obs_dim,)), jnp.ones((obs_dim,)))
    opt_state = _optimizer(config).init(params)
    return _Carry(env, params, opt_state, normalizer, jnp.asarray(config.kl_coef), jnp.zeros((), jnp.int32))


def _policy(params: Params, normalizer: Normalizer, obs: Array) -> Array:
    return nets.mlp(params.policy, normalize(normalizer, obs))


def _value(params: Params, normalizer: Normalizer, obs: Array) -> Array:
    return nets.mlp(params.value, normalize(normalizer, obs))[..., 0]


def _env_step(config: Config, task: control.Task, env: _Env, a: Array, reset_state: Array):
    """One step of one env with the policy's action a (clipped to the bounds, then shielded)."""
    lo, hi = control.input_bounds(task)
    u = jnp.clip(a, lo, hi)
    if config.shield:
        u_exec, feasible = shielded_input(task, env.state, u, config.shield_margin)
    else:
        u_exec, feasible = u, jnp.array(True)
    out = control.step_continuous(task, env.state, u_exec[0], env.t)
    t1 = env.t + 1
    terminal = out.terminated | out.violated
    done = terminal | (t1 >= task.horizon)
    ret = env.ret + out.reward
    fresh = _Env(reset_state, jnp.zeros((), jnp.int32), jnp.zeros(()))
    nxt = jax.tree.map(lambda x, y: jnp.where(done, x, y), fresh, _Env(out.state, t1, ret))
    corrected = jnp.any(jnp.abs(u_exec - u) > 1e-9)
    # SPI windows (DESIGN.md §2): one closes every 100 steps, at a violation, or at the episode's end
    closes = out.violated | (t1 % SPI_WINDOW == 0) | done
    score = jnp.where(closes, jnp.where(out.violated, t1 - SPI_WINDOW * ((t1 - 1) // SPI_WINDOW), SPI_WINDOW), 0)
    return nxt, (out, terminal, done, ret, corrected, ~feasible, closes, score)


def evaluate(config: Config, task: control.Task, params: Params, normalizer: Normalizer, key: Array):
    """Episodes with the mean action (shielded when the config says so): (mean return, violation rate)."""

    def episode(key):
        def body(c, _):
            env, alive, ret, violated = c
            a = _policy(params, normalizer, task.observe(env.state))
            nxt, (out, _, done, *_) = _env_step(config, task, env, a, env.state)
            return (
                nxt,
                alive & ~done,
                ret + jnp.where(alive, out.reward, 0.0),
                violated | (alive & out.violated),
            ), None

        env = _Env(task.reset(key), jnp.zeros((), jnp.int32), jnp.zeros(()))
        (_, _, ret, violated), _ = lax.scan(
            body, (env, jnp.array(True), jnp.zeros(()), jnp.array(False)), None, task.horizon
        )
        return ret, violated

    ret, violated = jax.vmap(episode)(jax.random.split(key, config.eval_episodes))
    return jnp.mean(ret), jnp.mean(violated)


def projected_policy_step(config: Config, task: control.Task, params: Params, normalizer: Normalizer, batch, states):
    """Projected-PO's policy update, eq (7)-(8) by :func:`cbfrl.safety.projected_step`, on the
    flat policy parameters θ = (μ-network, log σ):

    * μ1 = ∇θ E[ρ Â] at θᵏ (the surrogate advantage, Â normalised);
    * μ2 = ∇θ E_s[min_j (b_j(s) − A_j(s) μθ(s))]: the expected CBF condition of the policy's mean
      input, its worst row at each state (rows of the nominal model, ``control.cbf_rows``: for
      CartPole exact, elsewhere linearised at the old mean);
    * H = ∇² E_s[KL(π_θᵏ ‖ π_θ)] + damping·I, used only through Fisher-vector products."""
    obs, a, logp_old, mean_old, adv, _ = batch
    theta0, unravel = jax.flatten_util.ravel_pytree((params.policy, params.log_std))
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    lo, hi = control.input_bounds(task)
    A, b = jax.vmap(lambda s, u: control.cbf_rows(task, s, jnp.clip(u, lo, hi)))(states, mean_old[:, 0])

    def policy(theta):
        pol, log_std = unravel(theta)
        return nets.mlp(pol, normalize(normalizer, obs)), log_std

    def surrogate(theta):
        mean, log_std = policy(theta)
        return jnp.mean(jnp.exp(log_prob(mean, log_std, a) - logp_old) * adv)

    def condition(theta):
        mean, _ = policy(theta)
        return jnp.mean(jnp.min(b - jnp.einsum("nkd,nd->nk", A, mean), axis=-1))

    def kl(theta):
        mean, log_std = policy(theta)
        return jnp.mean(gaussian_kl(mean_old, params.log_std, mean, log_std))

    res = safety.projected_step(
        jax.grad(surrogate)(theta0),
        jax.grad(condition)(theta0),
        safety.kl_hvp(kl, theta0, config.cg_damping),
        config.delta,
        constraint=condition(theta0) if config.constraint_value else None,
        metric=config.metric,
        cg_iters=config.cg_iters,
    )
    return unravel(theta0 + res.step)


def iteration(config: Config, task: control.Task, c: _Carry, key: Array) -> tuple[_Carry, tuple]:
    """One rollout of ``n_steps × n_envs`` transitions and one update of the variant."""
    k_roll, k_reset, k_upd = jax.random.split(key, 3)
    optimizer = _optimizer(config)

    def rollout_step(env, xs):
        k, k_r = xs
        s0 = env.state
        obs = jax.vmap(task.observe)(env.state)
        mean = _policy(c.params, c.normalizer, obs)
        a = mean + jnp.exp(c.params.log_std) * jax.random.normal(k, mean.shape)
        resets = jax.vmap(task.reset)(jax.random.split(k_r, config.n_envs))
        env, (out, terminal, done, ret, corrected, infeasible, closes, score) = jax.vmap(
            lambda e, a_, r: _env_step(config, task, e, a_, r)
        )(env, a, resets)
        record = (
            obs,
            a,
            log_prob(mean, c.params.log_std, a),
            mean,
            out.reward,
            out.cost,
            jax.vmap(task.observe)(out.state),
        )
        return env, (*record, terminal, done, ret, corrected, infeasible, closes, score, s0)

    keys = (jax.random.split(k_roll, config.n_steps), jax.random.split(k_reset, config.n_steps))
    env, rollout = lax.scan(rollout_step, c.env, keys)
    (
        obs,
        a,
        logp_old,
        mean_old,
        reward,
        cost,
        next_obs,
        terminal,
        done,
        ret,
        corrected,
        infeasible,
        closes,
        score,
        states,
    ) = rollout
    learn_reward = reward - config.penalty * cost if config.variant == "penalized" else reward
    values = _value(c.params, c.normalizer, obs)
    next_values = _value(c.params, c.normalizer, next_obs)
    adv = gae(learn_reward, values, next_values, terminal * 1.0, done * 1.0, config.gamma, config.gae_lambda)
    returns = adv + values
    flat = jax.tree.map(lambda x: x.reshape(config.batch, *x.shape[2:]), (obs, a, logp_old, mean_old, adv, returns))

    def loss_fn(params: Params, mb, beta):
        o, a_, lp_old, m_old, ad, rt = mb
        mean = _policy(params, c.normalizer, o)
        ratio = jnp.exp(log_prob(mean, params.log_std, a_) - lp_old)
        ad = (ad - ad.mean()) / (ad.std() + 1e-8)
        kl = jnp.mean(gaussian_kl(m_old, c.params.log_std, mean, params.log_std))
        entropy = jnp.sum(params.log_std + 0.5 * jnp.log(2 * jnp.pi * jnp.e))
        v_loss = jnp.mean((_value(params, c.normalizer, o) - rt) ** 2)
        if config.variant == "projected":  # the policy moves by the projected step below; Adam fits V
            return config.value_coef * v_loss
        return -jnp.mean(ratio * ad) + beta * kl + config.value_coef * v_loss - config.entropy_coef * entropy

    def epoch(carry, k):
        params, opt_state = carry
        perm = jax.random.permutation(k, config.batch).reshape(config.minibatches, -1)

        def minibatch(carry, idx):
            params, opt_state = carry
            grads = jax.grad(loss_fn)(params, jax.tree.map(lambda x: x[idx], flat), c.kl_coef)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), None

        return lax.scan(minibatch, (params, opt_state), perm)[0], None

    (params, opt_state), _ = lax.scan(epoch, (c.params, c.opt_state), jax.random.split(k_upd, config.epochs))
    if config.variant == "projected":
        flat_states = states.reshape(config.batch, -1)
        policy, log_std = projected_policy_step(config, task, c.params, c.normalizer, flat, flat_states)
        params = params._replace(policy=policy, log_std=log_std)
    kl = jnp.mean(gaussian_kl(flat[3], c.params.log_std, _policy(params, c.normalizer, flat[0]), params.log_std))
    beta = jnp.where(
        kl > 1.5 * config.kl_target, c.kl_coef * 2, jnp.where(kl < config.kl_target / 1.5, c.kl_coef / 2, c.kl_coef)
    )
    beta = jnp.maximum(beta, config.kl_coef_min)
    # the normaliser moves after the update, so the update saw the statistics the rollout used
    normalizer = update_normalizer(c.normalizer, flat[0])
    c = _Carry(env, params, opt_state, normalizer, beta, c.step + config.batch)
    stats = (
        jnp.sum(done),
        jnp.sum(jnp.where(done, ret, 0.0)),
        jnp.sum(cost),
        jnp.sum(corrected),
        jnp.sum(infeasible),
        jnp.sum(score),
        jnp.sum(closes),
        kl,
    )
    return c, stats


def block(config: Config, task: control.Task, c: _Carry, key: Array) -> tuple[_Carry, Block]:
    """``eval_every`` iterations, then a deterministic evaluation."""
    k_it, k_eval = jax.random.split(key)
    c, (episodes, return_sum, cost, corrected, infeasible, spi_sum, spi_windows, kl) = lax.scan(
        lambda c, k: iteration(config, task, c, k), c, jax.random.split(k_it, config.eval_every)
    )
    ret, violation_rate = evaluate(config, task, c.params, c.normalizer, k_eval)
    return c, Block(
        eval_step=c.step,
        ner=metrics.ner_affine(ret, task.r_low, task.r_high),
        eval_return=ret,
        eval_violation_rate=violation_rate,
        episodes=jnp.sum(episodes),
        return_sum=jnp.sum(return_sum),
        cost=jnp.sum(cost),
        corrections=jnp.sum(corrected),
        infeasible=jnp.sum(infeasible),
        spi_sum=jnp.sum(spi_sum),
        spi_windows=jnp.sum(spi_windows),
        kl=kl[-1],
        kl_coef=c.kl_coef,
    )


def block_keys(config: Config, key: Array) -> Array:
    """The ``[n_evals]`` keys of run ``key``'s blocks."""
    return jax.random.split(jax.random.split(key, 4)[3], config.n_evals)


def train(config: Config, task: control.Task, key: Array) -> tuple[Params, Block]:
    """One run, :func:`init` then ``n_evals`` :func:`block` s: ``(final params, Block [E])``."""
    final, blocks = lax.scan(lambda c, k: block(config, task, c, k), init(config, task, key), block_keys(config, key))
    return final.params, blocks
