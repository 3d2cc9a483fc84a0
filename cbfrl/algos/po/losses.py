"""Policy optimization's data and losses: the rollout both drivers record, its advantages
(GAE), the learning reward, and PPO's loss parts."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from cbfrl.algos.po.config import Config
from cbfrl.algos.po.networks import (
    Learner,
    Normalizer,
    Params,
    gaussian_kl,
    log_prob,
    policy_mean,
    update_normalizer,
    value,
)

Array = jax.Array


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


def discounted_returns(acc: Array, rewards: Array, done: Array, gamma: float) -> tuple[Array, Array]:
    """Each env's running discounted return ``G_t = γ G_{t−1} + r_t`` over a ``[T, E]`` rollout
    from ``acc: [E]``, restarted after an episode's end: ``(acc after the rollout, G: [T, E])``."""

    def step(g, x):
        r, d = x
        g = gamma * g + r
        return g * (1 - d), g

    # in the rewards' precision (a float32 rollout under x64 keeps its carry float32)
    out, seen = lax.scan(step, acc.astype(rewards.dtype), (rewards, done.astype(rewards.dtype)))
    return out.astype(acc.dtype), seen


class Rollout(NamedTuple):
    """``[T, E, ...]`` transitions of one iteration, as either driver records them."""

    obs: Array
    action: Array
    """The policy's own sample (Guided-PO: the RL part a_RL, before φ and u_CBF)."""
    logp: Array
    mean: Array
    reward: Array
    cost: Array
    next_obs: Array
    terminal: Array
    done: Array
    A: Array
    """``[T, E, m, d]`` CBF rows at each state (m = 0 when the config needs none)."""
    b: Array
    guide_target: Array
    """``guide_decay · φ_k(s) + u_CBF``: what φ_{k+1}(s) is fitted to (Guided-PO)."""


class Batch(NamedTuple):
    """A rollout flattened to ``[N]`` samples, with its advantages and value targets."""

    obs: Array
    action: Array
    logp: Array
    """log π_old(a|s)."""
    mean: Array
    """μ_old(s)."""
    adv: Array
    """GAE(γ, λ) advantages Â."""
    returns: Array
    """Value targets Â + V(s)."""


def learning_reward(config: Config, c: Learner, ro: Rollout) -> tuple[Array, Normalizer, Array]:
    """The reward the critic learns (Penalized-PO's ``r − λ·cost``), scaled by the running
    standard deviation of the discounted return where ``reward_scale``: ``(reward, return
    statistics, running returns)`` after this rollout."""
    reward = ro.reward - config.penalty * ro.cost if config.parts.penalty else ro.reward
    if not config.reward_scale:
        return reward, c.return_stats, c.return_acc
    # scaled by the statistics before this rollout, which then join them (as the observations')
    scale = jnp.sqrt(c.return_stats.var[0] + 1e-8)
    return_acc, seen = discounted_returns(c.return_acc, reward, ro.done * 1.0, config.gamma)
    return_stats = update_normalizer(c.return_stats, seen.reshape(-1, 1))
    return jnp.clip(reward / scale, -10.0, 10.0), return_stats, return_acc


def ppo_losses(params: Params, old_log_std: Array, normalizer: Normalizer, mb: Batch) -> tuple[Array, ...]:
    """PPO's parts on a minibatch: ``(−E[ρ Â], E[(V − R̂)²], E[KL(π_old ‖ π)], H(π))``, with
    ρ = π/π_old and Â normalised over the minibatch (Schulman et al. 2017, §4)."""
    mean = policy_mean(params, normalizer, mb.obs)
    ratio = jnp.exp(log_prob(mean, params.log_std, mb.action) - mb.logp)
    ad = (mb.adv - mb.adv.mean()) / (mb.adv.std() + 1e-8)
    kl = jnp.mean(gaussian_kl(mb.mean, old_log_std, mean, params.log_std))
    entropy = jnp.sum(params.log_std + 0.5 * jnp.log(2 * jnp.pi * jnp.e))
    v_loss = jnp.mean((value(params, normalizer, mb.obs) - mb.returns) ** 2)
    return -jnp.mean(ratio * ad), v_loss, kl, entropy
