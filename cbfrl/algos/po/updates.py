"""Policy optimization's update (:func:`update`): PPO's epochs fit the value network (and move
the policy where the variant moves by them), then the variant's policy step
(:data:`cbfrl.algos.po.steps.POLICY_STEPS`); and what a block's updates measured."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax import lax

from cbfrl.algos import base
from cbfrl.algos.po.config import Config
from cbfrl.algos.po.losses import Batch, Rollout, gae, learning_reward, ppo_losses
from cbfrl.algos.po.networks import (
    Learner,
    Params,
    cost_value,
    gaussian_kl,
    optimizer,
    policy_mean,
    update_normalizer,
    value,
)
from cbfrl.algos.po.steps import POLICY_STEPS, StepInput, StepStats, fit_cost_value, lagrange_step

Array = jax.Array
KL_COEF_MAX = 1e6
"""β of the adaptive KL penalty never grows beyond this (a float32-safe bound)."""


class StepSummary(NamedTuple):
    """The policy updates of one block, both drivers' ``Block.extra`` (a run's metrics record each
    field as ``safety/<name>``)."""

    kl: Array
    """Mean KL(π_old ‖ π) of the block's last update."""
    kl_coef: Array
    """β of the adaptive KL penalty after the block."""
    kl_max: Array
    """The largest measured mean KL of the block's updates (Lemma 4: ≤ 1.5 δ for the projected
    variants, by the line search)."""
    lam_max: Array
    """Projected-, Guided-PO: the largest λ of eq (36) in the block (before the trust region
    bounds the step)."""
    bounded: Array
    """Updates whose eq (36) step left the trust region and was put on its boundary."""
    recoveries: Array
    """Updates that took a recovery step (no step within δ met the linearised CBF condition, or
    CPO's and PCPO's cost constraint)."""
    reward_steps: Array
    """Updates that moved θ by a step with a reward part: not a recovery, and accepted (α > 0)."""
    alpha_min: Array
    """The smallest step fraction the line search accepted (0: a rejected step)."""
    condition_before: Array
    condition_after: Array
    """Projected-, Guided-PO: the measured expected CBF condition before the block's first and
    after its last update."""
    guide_norm: Array
    """Guided-PO: mean ‖φ_k(s)‖ of the compensator on the last rollout's states, after its fit."""
    row_a_max: Array
    row_b_max: Array
    """The largest |A_jk| and |b_j| of the CBF rows the block's rollouts recorded."""
    multiplier_max: Array
    """PPO-Lagrangian: the largest multiplier on the cost in the block."""
    nu_max: Array
    """CPO, PCPO: the largest multiplier ν of the cost constraint in the block."""
    cost_binds: Array
    """CPO, PCPO: updates on which the linearised cost constraint was binding."""
    cost_before: Array
    cost_after: Array
    """CPO, PCPO: the cost constraint's value J_c − d before the block's first update, and as
    the cost surrogate predicted it after its last."""


class Losses(NamedTuple):
    """Both drivers' ``Block.losses``: the means over a block's updates (a run's metrics record
    each field as ``loss/<name>``)."""

    policy: Array
    value: Array
    entropy: Array


def block_losses(steps: StepStats) -> Losses:
    """The means of a block's ``[I]`` updates' losses."""
    return Losses(jnp.mean(steps.policy_loss), jnp.mean(steps.value_loss), jnp.mean(steps.entropy))


def step_summary(steps: StepStats, kl_coef: Array) -> StepSummary:
    """The summary of a block's ``[I]`` updates (either driver), β after them."""
    recovery = (steps.case == 2) | (steps.cost_case == 2)
    return StepSummary(
        kl=steps.kl[-1],
        kl_coef=kl_coef,
        kl_max=jnp.max(steps.kl),
        lam_max=jnp.max(steps.lam),
        bounded=jnp.sum(steps.case == 1),
        recoveries=jnp.sum(recovery),
        reward_steps=jnp.sum(~recovery & (steps.alpha > 0)),
        alpha_min=jnp.min(steps.alpha),
        condition_before=steps.condition_before[0],
        condition_after=steps.condition_after[-1],
        guide_norm=steps.guide_norm[-1],
        row_a_max=jnp.max(steps.row_a_max),
        row_b_max=jnp.max(steps.row_b_max),
        multiplier_max=jnp.max(steps.multiplier),
        nu_max=jnp.max(steps.nu),
        cost_binds=jnp.sum(steps.cost_case == 1),
        cost_before=steps.cost_before[0],
        cost_after=steps.cost_after[-1],
    )


def update(config: Config, learner: Learner, ro: Rollout, key: Array, lo, hi) -> tuple[Learner, StepStats]:
    """One update of the variant from one rollout, the input box ``[lo, hi]`` given for the
    condition's rows: ``(learner, what the update measured)``. PPO's epochs fit the value net
    (and move the policy in the PPO-step variants), then the variant's :data:`POLICY_STEPS`."""
    k_upd, k_guide = jax.random.split(key)
    opt = optimizer(config)
    c = learner
    learn_reward, return_stats, return_acc = learning_reward(config, c, ro)
    values = value(c.params, c.normalizer, ro.obs)
    next_values = value(c.params, c.normalizer, ro.next_obs)
    adv = gae(learn_reward, values, next_values, ro.terminal * 1.0, ro.done * 1.0, config.gamma, config.gae_lambda)
    returns = adv + values
    n = config.batch
    lagrange, lagrange_opt = c.lagrange, c.lagrange_opt
    cost_adv = cost_returns = None
    if config.cost_critic:
        cost_values = cost_value(c, ro.obs)
        next_cost_values = cost_value(c, ro.next_obs)
        cost_adv = gae(
            ro.cost, cost_values, next_cost_values, ro.terminal * 1.0, ro.done * 1.0, config.gamma, config.gae_lambda
        )
        cost_returns = (cost_adv + cost_values).reshape(n)
    if config.parts.multiplier:
        # the multiplier first, on this rollout's cost per step (OmniSafe's order), then the
        # policy's advantage (Â_r − λ Â_c) / (1 + λ) with the cost critic's GAE
        lagrange, lagrange_opt = lagrange_step(config, c, jnp.mean(ro.cost))
        adv = (adv - lagrange * cost_adv) / (1 + lagrange)
    batch = Batch(ro.obs, ro.action, ro.logp, ro.mean, adv, returns)
    flat = jax.tree.map(lambda x: x.reshape(n, *x.shape[2:]), batch)

    def loss_fn(params: Params, mb: Batch, beta):
        surrogate, v_loss, kl, entropy = ppo_losses(params, c.params.log_std, c.normalizer, mb)
        if not config.ppo_step:  # the policy moves by the variant's own step; Adam fits V
            return config.value_coef * v_loss
        return surrogate + beta * kl + config.value_coef * v_loss - config.entropy_coef * entropy

    def epoch(carry, k):
        perm = jax.random.permutation(k, n).reshape(config.minibatches, -1)

        def minibatch(carry, idx):
            params, opt_state = carry
            grads = jax.grad(loss_fn)(params, jax.tree.map(lambda x: x[idx], flat), c.kl_coef)
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), None

        return lax.scan(minibatch, carry, perm)[0], None

    (params, opt_state), _ = lax.scan(epoch, (c.params, c.opt_state), jax.random.split(k_upd, config.epochs))
    cost_net, cost_opt = c.cost_value, c.cost_opt
    if config.cost_critic:
        assert cost_returns is not None
        cost_net, cost_opt = fit_cost_value(config, c, flat.obs, cost_returns, jax.random.fold_in(k_guide, 1))
    x = StepInput(config, c, ro, flat, cost_adv, lagrange, jnp.asarray(lo), jnp.asarray(hi), k_guide)
    params, guide, guide_opt, step = POLICY_STEPS[config.variant](x, params)
    kl = jnp.mean(gaussian_kl(flat.mean, c.params.log_std, policy_mean(params, c.normalizer, flat.obs), params.log_std))
    beta = jnp.where(
        kl > 1.5 * config.kl_target, c.kl_coef * 2, jnp.where(kl < config.kl_target / 1.5, c.kl_coef / 2, c.kl_coef)
    )
    # only Penalized-PO uses β; the projected variants' steps of KL ≈ δ > 1.5 × kl_target would
    # double it every iteration, to infinity
    beta = jnp.clip(beta, config.kl_coef_min, KL_COEF_MAX) if config.ppo_step else c.kl_coef
    # the normaliser moves after the update, so the update saw the statistics the rollout used
    normalizer = update_normalizer(c.normalizer, flat.obs)
    rows = {"row_a_max": jnp.max(jnp.abs(ro.A), initial=0.0), "row_b_max": jnp.max(jnp.abs(ro.b), initial=0.0)}
    learner = Learner(
        params=params,
        opt_state=opt_state,
        normalizer=normalizer,
        kl_coef=beta,
        guide=guide,
        guide_opt=guide_opt,
        cost_value=cost_net,
        cost_opt=cost_opt,
        lagrange=lagrange,
        lagrange_opt=lagrange_opt,
        return_stats=return_stats,
        return_acc=return_acc,
    )
    surrogate, v_loss, _, entropy = ppo_losses(params, c.params.log_std, c.normalizer, flat)
    losses = {"policy_loss": surrogate, "value_loss": v_loss, "entropy": entropy}
    return learner, step._replace(kl=kl, **rows, **losses)


def block_keys(config: Config, key: Array) -> Array:
    """The ``[n_evals]`` keys of run ``key``'s blocks."""
    return base.block_keys(key, config.n_evals)
