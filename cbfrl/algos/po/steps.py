"""Policy optimization's policy steps, one per variant (:data:`POLICY_STEPS`), taken after PPO's
epochs: Projected-PO's eq (7)-(8), (36) (:func:`projected_policy_step`), Guided-PO's with the fit
of its compensator φ (eq 32), CPO's and PCPO's steps on the cost constraint
(:func:`cost_policy_step`), and PPO-Lagrangian's multiplier (:func:`lagrange_step`)."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.flatten_util
import jax.numpy as jnp
import optax
from jax import lax

from cbfrl import nets, safety
from cbfrl.algos.po.config import Config
from cbfrl.algos.po.losses import Batch, Rollout
from cbfrl.algos.po.networks import (
    Learner,
    Normalizer,
    Params,
    compensation,
    gaussian_kl,
    guide_optimizer,
    log_prob,
    normalize,
    optimizer,
)

Array = jax.Array


class StepStats(NamedTuple):
    """What one policy update measured; a field a variant does not have is 0."""

    kl: Array
    """The measured mean KL(π_old ‖ π_new) over the rollout's states."""
    alpha: Array
    """The fraction of the step the line search accepted (1 for PPO's epochs)."""
    lam: Array
    """Projected-, Guided-PO: λ of eq (36), the projection's multiplier."""
    case: Array
    """Projected-, Guided-PO: 0 eq (36)'s step; 1 put on the trust region's boundary; 2 a
    recovery step (:func:`cbfrl.safety.projected_step`)."""
    condition_before: Array
    condition_after: Array
    """Projected-, Guided-PO: the measured expected CBF condition C(θ) before and after the update."""
    multiplier: Array
    """PPO-Lagrangian: the multiplier λ on the cost after the update."""
    nu: Array
    """CPO, PCPO: ν, the cost constraint's multiplier."""
    cost_case: Array
    """CPO, PCPO: :attr:`cbfrl.safety.CostStep.case` (0 free, 1 binding, 2 a recovery step)."""
    cost_before: Array
    cost_after: Array
    """CPO, PCPO: the cost constraint's value J_c − d before, and as the cost surrogate predicts
    it after the update."""
    guide_norm: Array
    """Guided-PO: mean ‖φ_k+1(s)‖ on the rollout's states after the fit."""
    row_a_max: Array
    row_b_max: Array
    """The largest |A_jk| and |b_j| of the CBF rows the rollout recorded (0 without rows)."""
    policy_loss: Array
    value_loss: Array
    entropy: Array
    """The update's losses on its rollout, at the parameters after it: PPO's clipped-free
    surrogate ``−E[r_θ Â]`` (Â normalised), the value loss ``E[(V − R)²]`` and the policy's
    entropy (the quantities SB3 logs as train/policy_gradient_loss, value_loss, entropy)."""


_INTEGER_STATS = ("case", "cost_case")


def step_stats(**given: Array) -> StepStats:
    """A :class:`StepStats` with the given fields and zeros elsewhere (the cases int32)."""
    zero = {f: jnp.zeros((), jnp.int32 if f in _INTEGER_STATS else None) for f in StepStats._fields}
    return StepStats(**{**zero, **given})


def projected_policy_step(
    config: Config, params: Params, normalizer: Normalizer, batch: Batch, A: Array, b: Array, offset, lo, hi
) -> tuple[nets.Params, Array, StepStats]:
    """Projected-PO's policy update, eq (7)-(8) by :func:`cbfrl.safety.projected_step` and
    :func:`cbfrl.safety.line_search`, on the flat policy parameters θ = (μ-network, log σ), from
    a :class:`Batch` (its returns unused): ``(policy, log σ, stats)``.

    * μ1 = ∇θ E[ρ Â] at θᵏ (the surrogate advantage, Â normalised);
    * μ2 = ∇θ C(θ), C(θ) = E_s[min_j m_j(s)] (``condition="margin"``; with "violation", of its
      negative part): the expected CBF condition of the policy's mean input
      u = μθ(s) + offset(s) (Guided-PO: the compensated one, offset = φ_k), its worst row at each
      state (rows ``A: [N, m, d]``, ``b: [N, m]``: the nominal model linearised at the proposed
      input), u clipped to the box as the env executes it (``condition_input="executed"``; its
      gradient is then zero in a component the box holds, which no step of θ can move). A row's
      margin counts only what the input box ``[lo, hi]`` can deliver:
      ``m_j = (b_j − A_j u) − min(0, b̄_j)`` with ``b̄_j = max_{lo≤u≤hi} (b_j − A_j u)``, so a state
      whose row no input satisfies asks for the best the box allows, not for more, and cannot
      dominate the gradient by the size of its violation;
    * H = ∇² E_s[KL(π_θᵏ ‖ π_θ)] + damping·I, used only through Fisher-vector products.

    Guided-PO with ``guide_step="reward"`` takes μ2 = 0: eq (7)'s reward step alone, its line
    search on the surrogate and the KL only; the condition is still measured before and after."""
    obs, a, logp_old, mean_old, adv = batch.obs, batch.action, batch.logp, batch.mean, batch.adv
    theta0, unravel = jax.flatten_util.ravel_pytree((params.policy, params.log_std))
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    best = b - jnp.sum(jnp.minimum(A * lo, A * hi), axis=-1)  # b̄_j: the row's slack at its best input
    shift = jnp.minimum(best, 0.0)

    def policy(theta):
        pol, log_std = unravel(theta)
        return nets.mlp(pol, normalize(normalizer, obs)), log_std

    def surrogate(theta):
        mean, log_std = policy(theta)
        return jnp.mean(jnp.exp(log_prob(mean, log_std, a) - logp_old) * adv)

    def condition(theta):
        mean, _ = policy(theta)
        u = mean + offset
        if config.condition_input == "executed":
            u = jnp.clip(u, lo, hi)
        slack = b - jnp.einsum("nkd,nd->nk", A, u) - shift
        if config.unit_rows:  # a row without u (‖A_j‖ = 0) is one the policy cannot move: left out
            norm = jnp.linalg.norm(A, axis=-1)
            slack = jnp.where(norm > 1e-12, slack / jnp.where(norm > 1e-12, norm, 1.0), jnp.inf)
            slack = jnp.where(jnp.all(norm <= 1e-12, axis=-1, keepdims=True), 0.0, slack)  # (no such row)
        margin = jnp.min(slack, axis=-1)
        return jnp.mean(margin if config.condition == "margin" else jnp.minimum(margin, 0.0))

    def kl(theta):
        mean, log_std = policy(theta)
        return jnp.mean(gaussian_kl(mean_old, params.log_std, mean, log_std))

    c0 = condition(theta0)
    reward_only = config.reward_only
    mu1 = jax.grad(surrogate)(theta0)
    res = safety.projected_step(
        mu1,
        jnp.zeros_like(mu1) if reward_only else jax.grad(condition)(theta0),  # a zero μ2: no projection
        safety.kl_hvp(kl, theta0, config.cg_damping),
        config.delta,
        constraint=c0 if config.constraint_value and not reward_only else None,
        reach=config.constraint_reach,
        metric=config.metric,
        cg_iters=config.cg_iters,
    )
    if not config.line_search:  # eq (36) as the paper applies it: the whole step
        theta = theta0 + res.step
        policy_, log_std = unravel(theta)
        stats = step_stats(kl=kl(theta), alpha=jnp.ones(()), lam=res.lam, case=res.case)
        return policy_, log_std, stats._replace(condition_before=c0, condition_after=condition(theta))
    # the reward step alone is searched on the surrogate alone (TRPO's rule), the condition recorded
    searched = (lambda theta: jnp.zeros((), theta.dtype)) if reward_only else condition
    ls = safety.line_search(theta0, res.step, kl, surrogate, searched, config.delta, recovering=res.case == 2)
    theta = theta0 + ls.alpha * res.step
    policy_, log_std = unravel(theta)
    after = condition(theta) if reward_only else ls.condition
    stats = step_stats(kl=ls.kl, alpha=ls.alpha, lam=res.lam, case=res.case)
    return policy_, log_std, stats._replace(condition_before=c0, condition_after=after)


def cost_policy_step(
    config: Config,
    params: Params,
    normalizer: Normalizer,
    batch: Batch,
    cost_adv: Array,
    excess: Array,
    solve: Callable[..., safety.CostStep],
) -> tuple[nets.Params, Array, StepStats]:
    """CPO's or PCPO's policy update (:func:`cbfrl.safety.cpo_step`, :func:`~cbfrl.safety.pcpo_step`,
    :func:`~cbfrl.safety.cost_line_search`) on the flat policy parameters θ: ``(policy, log σ, stats)``.

    * g = ∇θ E[ρ Â] (the surrogate advantage, Â normalised, as in Projected-PO);
    * b = ∇θ E[ρ Â_c], the cost surrogate: Â_c the cost critic's GAE, in the units of the cost per
      step (centred, not scaled), so that ``c + bᵀΔ`` predicts the rollout's cost per step after
      the step against the limit, ``c = J_c − d`` (``excess``);
    * H = ∇² E_s[KL(π_θᵏ ‖ π_θ)] + damping·I through Fisher-vector products, as in Projected-PO;

    ``solve(g, b, c, hvp)`` is the variant's step (:func:`_cpo` or :func:`_pcpo`)."""
    obs, a, logp_old, mean_old, adv = batch.obs, batch.action, batch.logp, batch.mean, batch.adv
    theta0, unravel = jax.flatten_util.ravel_pytree((params.policy, params.log_std))
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    cost_adv = cost_adv - cost_adv.mean()

    def policy(theta):
        pol, log_std = unravel(theta)
        return nets.mlp(pol, normalize(normalizer, obs)), log_std

    def ratio(theta):
        mean, log_std = policy(theta)
        return jnp.exp(log_prob(mean, log_std, a) - logp_old)

    def surrogate(theta):
        return jnp.mean(ratio(theta) * adv)

    def cost(theta):
        return jnp.mean(ratio(theta) * cost_adv)

    def kl(theta):
        mean, log_std = policy(theta)
        return jnp.mean(gaussian_kl(mean_old, params.log_std, mean, log_std))

    g, b = jax.grad(surrogate)(theta0), jax.grad(cost)(theta0)
    hvp = safety.kl_hvp(kl, theta0, config.cg_damping)
    excess = excess.astype(theta0.dtype)
    res = solve(config, g, b, excess, hvp)
    ls = safety.cost_line_search(
        theta0, res.step, kl, surrogate, cost, excess, config.delta, recovering=res.case == 2, kl_slack=1.5
    )
    policy_, log_std = unravel(theta0 + ls.alpha * res.step)
    stats = step_stats(kl=ls.kl, alpha=ls.alpha, nu=res.nu, cost_case=res.case)
    stats = stats._replace(cost_before=excess, cost_after=excess + ls.condition)
    return policy_, log_std, stats


def _fit(net, state, opt, normalizer: Normalizer, obs: Array, target: Array, passes: int, minibatches: int, key):
    """``net ≈ target`` on the normalised observations by least squares: ``passes`` Adam passes of
    ``minibatches`` minibatches each: ``(net, optimizer state)``."""
    n = obs.shape[0]

    def loss(net, o, t):
        return jnp.mean(jnp.sum((nets.mlp(net, normalize(normalizer, o)) - t) ** 2, axis=-1))

    def epoch(carry, k):
        perm = jax.random.permutation(k, n).reshape(minibatches, -1)

        def minibatch(carry, idx):
            net, state = carry
            updates, state = opt.update(jax.grad(loss)(net, obs[idx], target[idx]), state, net)
            return (optax.apply_updates(net, updates), state), None

        return lax.scan(minibatch, carry, perm)[0], None

    return lax.scan(epoch, (net, state), jax.random.split(key, passes))[0]


def fit_guide(config: Config, learner: Learner, obs: Array, target: Array, key: Array):
    """φ_{k+1}(s) ≈ the rollout's ``guide_target``: ``guide_epochs`` Adam passes of least squares."""
    opt, n = guide_optimizer(config), learner.normalizer
    return _fit(learner.guide, learner.guide_opt, opt, n, obs, target, config.guide_epochs, config.minibatches, key)


def lagrange_step(config: Config, learner: Learner, cost_rate: Array) -> tuple[Array, optax.OptState]:
    """PPO-Lagrangian's multiplier from the rollout's cost per step J_c against the limit d: one
    Adam step ascending ``λ (J_c − d)``, λ kept ≥ 0; or the PID Lagrangian (``lagrange_update``)."""
    cost_rate = cost_rate.astype(jnp.float32)  # (float32, as λ, in x64 runs too)
    if config.lagrange_update == "pid":
        kp, ki, kd = config.pid_gains
        scale = 1000.0  # the gains act on costs per 1000 steps
        integral, previous = learner.lagrange_opt
        error = scale * (cost_rate - config.cost_limit)
        integral = jnp.maximum(0.0, integral + error)
        rise = jnp.maximum(0.0, scale * cost_rate - previous)
        lagrange = jnp.maximum(0.0, kp * error + ki * integral + kd * rise)
        return lagrange.astype(jnp.float32), (integral, scale * cost_rate)
    opt = optax.adam(config.lagrange_lr)
    grad = (config.cost_limit - cost_rate).astype(learner.lagrange.dtype)
    updates, state = opt.update(grad, learner.lagrange_opt, learner.lagrange)
    return jnp.maximum(optax.apply_updates(learner.lagrange, updates), 0.0), state


def fit_cost_value(config: Config, learner: Learner, obs: Array, target: Array, key: Array):
    """PPO-Lagrangian's cost critic V_c(s) ≈ the cost returns, fitted like the reward critic
    (``epochs`` passes, its step size and clipping)."""
    net, state = learner.cost_value, learner.cost_opt
    return _fit(
        net, state, optimizer(config), learner.normalizer, obs, target[:, None], config.epochs, config.minibatches, key
    )


class StepInput(NamedTuple):
    """What a variant's policy step sees: the rollout, flat, after PPO's epochs (which fitted V,
    and moved the policy in the PPO-step variants)."""

    config: Config
    learner: Learner
    """The learner before the update."""
    ro: Rollout
    flat: Batch
    cost_adv: Array | None
    """The cost critic's GAE (the cost-critic variants; None otherwise)."""
    lagrange: Array
    """PPO-Lagrangian's multiplier after its step (the learner's otherwise)."""
    lo: Array
    hi: Array
    key: Array


def _ppo_step_done(x: StepInput, params: Params) -> tuple[Params, Any, Any, StepStats]:
    """Penalized-PO: PPO's epochs moved the policy already (its KL is filled in by the update)."""
    return params, x.learner.guide, x.learner.guide_opt, step_stats(alpha=jnp.ones(()))


def _lagrangian_step_done(x: StepInput, params: Params) -> tuple[Params, Any, Any, StepStats]:
    """PPO-Lagrangian: PPO's epochs moved the policy already; the multiplier is recorded."""
    return params, x.learner.guide, x.learner.guide_opt, step_stats(alpha=jnp.ones(()), multiplier=x.lagrange)


def _cbf_step(x: StepInput, params: Params) -> tuple[Params, Any, Any, StepStats]:
    """Projected-PO: the policy moves by eq (7)-(8), (36) on the rollout's CBF rows."""
    c, n = x.learner, x.config.batch
    A = x.ro.A.reshape(n, *x.ro.A.shape[2:])
    b = x.ro.b.reshape(n, *x.ro.b.shape[2:])
    offset = compensation(x.config, c, x.flat.obs)
    policy, log_std, step = projected_policy_step(x.config, c.params, c.normalizer, x.flat, A, b, offset, x.lo, x.hi)
    return params._replace(policy=policy, log_std=log_std), c.guide, c.guide_opt, step


def _guided_step(x: StepInput, params: Params) -> tuple[Params, Any, Any, StepStats]:
    """Guided-PO: Projected-PO's step for the RL part, then φ fitted to its new target (eq 32)."""
    params, _, _, step = _cbf_step(x, params)
    c, n = x.learner, x.config.batch
    guide, guide_opt = fit_guide(x.config, c, x.flat.obs, x.ro.guide_target.reshape(n, -1), x.key)
    phi = nets.mlp(guide, normalize(c.normalizer, x.flat.obs))
    return params, guide, guide_opt, step._replace(guide_norm=jnp.mean(jnp.linalg.norm(phi, axis=-1)))


def _cost_step(
    x: StepInput, params: Params, solve: Callable[..., safety.CostStep]
) -> tuple[Params, Any, Any, StepStats]:
    """CPO, PCPO: one trust-region step on the linearised cost constraint ``c = J_c − d``."""
    c, n = x.learner, x.config.batch
    excess = jnp.mean(x.ro.cost) - x.config.cost_limit  # c = J_c − d, per step
    assert x.cost_adv is not None  # (the cost-critic variants)
    policy, log_std, step = cost_policy_step(
        x.config, c.params, c.normalizer, x.flat, x.cost_adv.reshape(n), excess, solve
    )
    return params._replace(policy=policy, log_std=log_std), c.guide, c.guide_opt, step


def _cpo(config: Config, g: Array, b: Array, excess: Array, hvp: Callable) -> safety.CostStep:
    return safety.cpo_step(g, b, excess, hvp, config.delta, cg_iters=config.cg_iters)


def _pcpo(config: Config, g: Array, b: Array, excess: Array, hvp: Callable) -> safety.CostStep:
    return safety.pcpo_step(g, b, excess, hvp, config.delta, metric=config.metric, cg_iters=config.cg_iters)


POLICY_STEPS: dict[str, Callable[[StepInput, Params], tuple[Params, Any, Any, StepStats]]] = {
    "penalized": _ppo_step_done,
    "lagrangian": _lagrangian_step_done,
    "projected": _cbf_step,
    "guided": _guided_step,
    "cpo": functools.partial(_cost_step, solve=_cpo),
    "pcpo": functools.partial(_cost_step, solve=_pcpo),
}
"""Each variant's policy step after PPO's epochs: ``(params after the epochs) → (params, φ, φ's
optimiser state, what the step measured)``."""
