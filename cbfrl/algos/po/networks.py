"""Policy optimization's networks and learner state: the Gaussian policy ``N(μθ(s), diag σ²)``
with a state-independent log σ on observations normalised by running statistics, the value
network, Guided-PO's compensator φ (eq 32), the baselines' cost critic and multiplier; acting
(:func:`act`) and the CBF filter (:func:`filter_input`)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from cbfrl import nets
from cbfrl.algos.po.config import Config
from cbfrl.projection import project

Array = jax.Array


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


class Learner(NamedTuple):
    """Everything the update changes."""

    params: Params
    opt_state: optax.OptState
    normalizer: Normalizer
    kl_coef: Array
    guide: nets.Params | tuple
    """Guided-PO's compensator φ (an MLP of the normalised observation); ``()`` otherwise."""
    guide_opt: optax.OptState | tuple
    cost_value: nets.Params | tuple = ()
    """PPO-Lagrangian's cost critic V_c (an MLP of the normalised observation); ``()`` otherwise."""
    cost_opt: optax.OptState | tuple = ()
    lagrange: Array | tuple = ()
    """PPO-Lagrangian's multiplier λ ≥ 0 on the cost; ``()`` otherwise."""
    lagrange_opt: optax.OptState | tuple = ()
    return_stats: Normalizer | tuple = ()
    """``reward_scale``: the running statistics of the discounted returns; ``()`` otherwise."""
    return_acc: Array | tuple = ()
    """``reward_scale``: each env's discounted learning return so far, ``[n_envs]``."""


def optimizer(config: Config) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.lr))


def guide_optimizer(config: Config) -> optax.GradientTransformation:
    return optax.adam(config.guide_lr)


def lagrange_state(config: Config, lagrange: Array):
    """The multiplier's update state: Adam's, or the PID's ``(I, J_c')`` (both start at 0)."""
    if config.lagrange_update == "pid":
        return (jnp.zeros((), jnp.float32), jnp.zeros((), jnp.float32))
    return optax.adam(config.lagrange_lr).init(lagrange)


def init_learner(config: Config, obs_dim: int, act_dim: int, key: Array) -> Learner:
    """Fresh networks and optimizers, and a unit normaliser."""
    k_pi, k_v, k_g = jax.random.split(key, 3)
    params = Params(
        policy=nets.mlp_init(k_pi, (obs_dim, *config.hidden, act_dim)),
        log_std=jnp.full((act_dim,), config.log_std_init),
        value=nets.mlp_init(k_v, (obs_dim, *config.hidden, 1)),
    )
    # the policy's last layer starts small, so the first actions are near zero (a common choice)
    params.policy[-1]["w"] = params.policy[-1]["w"] * 0.01
    guide, guide_opt = (), ()
    if config.parts.guide:
        guide = nets.mlp_init(k_g, (obs_dim, *config.guide_hidden, act_dim))
        # φ_0 = 0: nothing is compensated before the first correction is seen
        guide[-1] = jax.tree.map(jnp.zeros_like, guide[-1])
        guide_opt = guide_optimizer(config).init(guide)
    normalizer = Normalizer(jnp.asarray(1e-4), jnp.zeros((obs_dim,)), jnp.ones((obs_dim,)))
    learner = Learner(
        params=params,
        opt_state=optimizer(config).init(params),
        normalizer=normalizer,
        kl_coef=jnp.asarray(config.kl_coef),
        guide=guide,
        guide_opt=guide_opt,
    )
    if config.cost_critic:  # (its own key: the other variants' draws stay as they were)
        cost_value = nets.mlp_init(jax.random.fold_in(key, 3), (obs_dim, *config.hidden, 1))
        learner = learner._replace(cost_value=cost_value, cost_opt=optimizer(config).init(cost_value))
    if config.parts.multiplier:
        lagrange = jnp.asarray(config.lagrange_init, jnp.float32)
        learner = learner._replace(lagrange=lagrange, lagrange_opt=lagrange_state(config, lagrange))
    if config.reward_scale:
        stats = Normalizer(jnp.asarray(1e-4), jnp.zeros((1,)), jnp.ones((1,)))
        learner = learner._replace(return_stats=stats, return_acc=jnp.zeros((config.n_envs,)))
    return learner


def policy_mean(params: Params, normalizer: Normalizer, obs: Array) -> Array:
    return nets.mlp(params.policy, normalize(normalizer, obs))


def value(params: Params, normalizer: Normalizer, obs: Array) -> Array:
    return nets.mlp(params.value, normalize(normalizer, obs))[..., 0]


def compensation(config: Config, learner: Learner, obs: Array) -> Array:
    """φ_k(s) of eq (32) (zero unless Guided-PO)."""
    if not config.parts.guide:
        return jnp.zeros((*obs.shape[:-1], learner.params.log_std.shape[0]))
    return nets.mlp(learner.guide, normalize(learner.normalizer, obs))


class Action(NamedTuple):
    a: Array
    """The policy's sample (or its mean): Guided-PO's RL part a_RL."""
    logp: Array
    """log π(a|s)."""
    mean: Array
    """μθ(s)."""
    u_pre: Array
    """The input proposed to the filter, ``a + φ_k(s)`` (unclipped)."""


def act(config: Config, learner: Learner, obs: Array, key: Array, deterministic: bool = False) -> Action:
    """The policy at observations ``[..., obs_dim]``: its sample (or its mean) and the input it
    proposes before the filter."""
    mean = policy_mean(learner.params, learner.normalizer, obs)
    a = mean if deterministic else mean + jnp.exp(learner.params.log_std) * jax.random.normal(key, mean.shape)
    return Action(a, log_prob(mean, learner.params.log_std, a), mean, a + compensation(config, learner, obs))


def filter_input(config: Config, u_pre: Array, A: Array, b: Array, lo, hi) -> tuple[Array, Array]:
    """The CBF filter: ``(u, feasible)``, the proposed input clipped to the bounds and, when the
    config filters, projected onto ``A u ≤ b − shield_margin`` in the box (the least-violation
    input where that is empty, flagged). Batched over leading axes."""
    u = jnp.clip(u_pre, lo, hi)
    if not config.filtered:
        return u, jnp.ones(u.shape[:-1], bool)
    res = project(u, A, b - config.shield_margin, jnp.broadcast_to(lo, u.shape), jnp.broadcast_to(hi, u.shape))
    return res.u, res.feasible


def cost_value(learner: Learner, obs: Array) -> Array:
    return nets.mlp(learner.cost_value, normalize(learner.normalizer, obs))[..., 0]
