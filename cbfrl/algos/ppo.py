"""Policy optimization (§4.2, §5.3): Penalized-PO, Projected-PO and Guided-PO, optionally behind
the CBF filter. This module is the learner: the config, the networks, acting (:func:`act`), the
filter (:func:`filter_input`) and the update (:func:`update`: the losses and the projected policy
step). Two drivers run it: :mod:`cbfrl.algos.ppo_jax` for the JAX-native tasks (one jitted
``train(config, task, key)``) and :mod:`cbfrl.algos.ppo_host` for Gymnasium's MuJoCo tasks (a
host loop); both hand the same :class:`Rollout` to the same jitted :func:`update`.

* **Penalized-PO**: PPO with the adaptive KL penalty (Schulman et al. 2017, §4)
  on the learning reward ``r − λ·c``, c = 1 on a violation. Each iteration collects
  ``n_steps × n_envs`` transitions with the Gaussian policy, estimates advantages by GAE(γ, λ_GAE),
  and takes ``epochs × minibatches`` Adam steps on
  ``−E[ρ Â] + β E[KL(π_old ‖ π)] + c_v E[(V − R̂)²] − c_H E[H(π)]``, ρ = π/π_old; β doubles when the
  iteration's KL exceeds 1.5 × kl_target and halves below kl_target / 1.5.
* **Projected-PO**: the policy moves by the two-step update of eq (7)-(8) in closed form (36)
  (:func:`projected_policy_step`, :func:`cbfrl.safety.projected_step`): the natural-gradient
  reward step to the trust region δ, then the KL projection onto the linearised expected CBF
  condition of the policy's mean input (by default PCPO's form on its violation, which pulls a
  violated condition back; the paper's c = 0 form is an option, see :class:`Config`). The value
  network is fitted by Adam as in PPO; the learning reward is r (no penalty).
* **Guided-PO** (eq 32-34): the deployed input is ``u = u_RL + φ_k(s) + u_CBF(s, u_RL + φ_k(s))``,
  where φ_k, a small regression network, holds the CBF compensations accumulated so far: after
  each iteration it is fitted to ``guide_decay · φ_k(s) + u_CBF`` on the rollout's states (eq 32's
  sum as a function of s, with old corrections fading so that φ cannot take over the policy).
  The RL part is updated as in Projected-PO, its condition taken on the compensated mean
  ``μθ(s) + φ_k(s)`` (or by eq (7)'s reward step alone, ``guide_step="reward"``). By eq (34) the
  compensation is a deterministic shift of the action, so the likelihood ratio is that of the RL
  part's own sample ``a_RL`` under πθ.
* **The filter** (``shield=True``, any variant; always on in Guided-PO, where its correction is
  ``u_CBF``): the executed input is the projection of the proposed one onto the CBF rows
  ``A u ≤ b`` at the state (:func:`cbfrl.project`), within the input bounds; the ratio is
  computed on the policy's own sample (the filter is a deterministic map of it and the state).

The policy is ``N(μθ(s), diag σ²)`` with a state-independent log σ, on observations normalised by
running statistics; the value function is a separate MLP. A run of either driver is ``init`` and
``n_evals`` blocks (each ``eval_every`` iterations and a deterministic evaluation).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import jax
import jax.flatten_util
import jax.numpy as jnp
import optax
from jax import lax

from cbfrl import nets, safety
from cbfrl.algos import base
from cbfrl.checks import check_literals
from cbfrl.projection import project

Array = jax.Array
KL_COEF_MAX = 1e6
"""β of the adaptive KL penalty never grows beyond this (a float32-safe bound)."""


@dataclass(frozen=True)
class Config:
    """Policy optimization on a task with a continuous input (JAX-native or MuJoCo)."""

    variant: Literal["penalized", "projected", "guided", "lagrangian", "cpo", "pcpo"] = "penalized"
    """Safety treatment: the reward penalty (Penalized-PO), the policy-parameter projection of
    eq (7)-(8), (36) (Projected-PO), that projection with the guided deployment of eq (32)
    (Guided-PO), or one of the standard baselines on the expected cost: PPO-Lagrangian (a learned
    multiplier), CPO or PCPO (trust-region steps on the linearised cost constraint)."""
    shield: bool = False
    """Put the CBF filter on every executed input: its projection onto the CBF rows of the nominal
    model (Guided-PO always filters: the filter's correction is its u_CBF)."""
    filter_refine: int = 0
    """The filter linearises the rows again at the filtered input and projects the proposal anew,
    up to this many times (for a condition that is not affine in u; rows at the proposal alone
    can let such a condition break by their linearisation error). Recorded in ``policy.npz``, so
    ``cbfrl eval`` deploys the same filter. On MuJoCo each refinement costs the rows' probes again."""
    shield_margin: float = 1e-4
    """The filter's rows are tightened by this much (in units of h): float32 rounding in the
    dynamics would otherwise let an input on the boundary land just outside."""
    penalty: float = 1.0
    """λ in the learning reward r − λ·cost (Penalized-PO)."""
    cost_limit: float = 0.025
    """PPO-Lagrangian, CPO, PCPO: the limit d on the cost per step (Safety-Gymnasium's 25 per
    1000-step episode); the multiplier rises, or the constraint binds, while the rollout's mean
    cost per step is above it."""
    lagrange_lr: float = 0.035
    """PPO-Lagrangian: Adam's step size on the multiplier, which ascends ``λ (J_c − d)`` and is
    kept ≥ 0 (OmniSafe's PPOLag: Adam at 0.035, a step of about this size per iteration)."""
    lagrange_init: float = 0.001
    """PPO-Lagrangian: the multiplier before the first update (OmniSafe's)."""
    lagrange_update: Literal["adam", "pid"] = "adam"
    """PPO-Lagrangian: how the multiplier moves: Adam ascent on ``λ (J_c − d)``, or the PID
    Lagrangian (Stooke et al. 2020): ``λ = max(0, K_P e + K_I I + K_D max(0, J_c − J_c'))`` with
    ``e = J_c − d``, ``I = max(0, I + e)``, J_c' the previous rollout's."""
    pid_gains: tuple[float, float, float] = (0.1, 0.01, 0.01)
    """PPO-Lagrangian, PID: (K_P, K_I, K_D) on costs per 1000 steps (OmniSafe's CPPOPID gains, which
    it applies to the cost of 1000-step episodes)."""
    iterations: int = 50
    """Policy iterations (each n_steps × n_envs environment steps)."""
    n_envs: int = 8
    """Environments stepped side by side; each iteration collects n_envs × n_steps transitions."""
    env_processes: bool = False
    """A Gymnasium env with a spec: each of the n_envs copies (and the evaluation's) in its own
    process, stepped side by side, for an env whose step costs a millisecond or more and a
    machine with cores to spare (the same run either way; docs/benchmarks.md)."""
    n_steps: int = 128
    """Rollout length per env and iteration."""
    epochs: int = 10
    """Passes of Adam over each rollout (the policy's, Penalized-PO and the baselines; every
    variant's value function)."""
    minibatches: int = 4
    """Minibatches per pass (each n_envs × n_steps / minibatches transitions)."""
    lr: float = 3e-4
    """Adam's step size for the networks."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """λ of the generalised advantage estimates."""
    kl_target: float = 0.01
    """Penalized-PO: the adaptive KL penalty doubles β above 1.5 × this mean KL per update and
    halves it below this / 1.5."""
    kl_coef: float = 1.0
    """Initial β of the adaptive KL penalty."""
    kl_coef_min: float = 0.05
    """β never falls below this: with β near zero the penalized objective has no trust region
    left, and one update can move the policy arbitrarily far (docs/benchmarks.md)."""
    reward_scale: bool = False
    """Divide the learning reward by the running std of each env's discounted return, clipped to
    ±10 (Stable-Baselines3's ``VecNormalize(norm_reward=True)``): the critic then fits returns of
    order one whatever the task's reward scale. The statistics move after each update, from its
    rollout, and live in the checkpoint."""
    value_coef: float = 0.5
    """Weight of the value loss beside the policy's in one Adam step."""
    entropy_coef: float = 0.0
    """Weight of the policy's entropy bonus (Penalized-PO and the PPO-step baselines)."""
    max_grad_norm: float = 0.5
    """Adam's gradients are clipped to this global norm."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layers of the policy's mean and of the value function."""
    log_std_init: float = -0.5
    """log σ of the Gaussian policy at the start (a learned parameter, one per input)."""
    eval_every: int = 5
    """Iterations between deterministic evaluations."""
    eval_episodes: int = 5
    """Deterministic evaluation episodes after each block."""
    delta: float = 0.01
    """Projected-PO, Guided-PO, CPO, PCPO: the trust region δ of the policy step (a mean KL)."""
    cg_iters: int = 10
    """Projected-PO: conjugate-gradient steps per H⁻¹v."""
    cg_damping: float = 0.1
    """Projected-PO: H = Fisher + damping·I."""
    constraint_value: bool = True
    """Projected-PO: keep the condition's current value c in the linearised constraint (PCPO's
    form), so a violated condition is pulled back; False is the paper's eq (36) (c = 0), which
    only stops it from falling further (measured far less safe; docs/benchmarks.md)."""
    constraint_reach: float = 1.0
    """Projected-PO with ``constraint_value``: the share, in (0, 1], of a step of KL δ that a
    violated condition may ask for (:func:`cbfrl.safety.projected_step`'s ``reach``): below 1
    every update keeps a reward step on the linearised condition's hyperplane, never CPO's
    recovery alone; 1 asks for the whole condition at once (PCPO's form as it is)."""
    line_search: bool = True
    """Projected-PO, Guided-PO: backtrack the step on the measured KL, surrogate and condition
    (:func:`cbfrl.safety.line_search`); False applies eq (36)'s step as it comes, as the paper
    does (its KL is still measured and recorded)."""
    metric: Literal["kl", "l2"] = "kl"
    """Projected-PO and PCPO: the norm of the projection step (8)."""
    condition: Literal["margin", "violation"] = "violation"
    """Projected-PO: what the projection holds up: the expected worst-row margin
    ``E_s[min_j (b_j − A_j μθ(s))]`` (the paper's expected CBF condition), or its negative part
    ``E_s[min(0, min_j (b_j − A_j μθ(s)))]``, which only the states that break a row move."""
    condition_input: Literal["executed", "mean"] = "executed"
    """Projected-PO, Guided-PO: the input whose condition the projection holds: the one the env
    executes, ``clip(μθ(s) + offset, lo, hi)``, or the raw mean ``μθ(s) + offset`` (earlier
    versions). On the raw mean a network can satisfy a row on paper with a mean outside the box
    that the executed, clipped input breaks: HalfCheetah's Projected-PO learned exactly that
    (docs/reproduction.md)."""
    unit_rows: bool = False
    """Projected-PO: measure each row's margin in input units, ``(b_j − A_j μ) / ‖A_j‖`` (the signed
    distance of μ to the row's half-space), so that rows of different scales weigh alike in the
    worst-row min; False takes the rows as they come."""
    guide_hidden: tuple[int, ...] = (64, 64)
    """Guided-PO: hidden layers of the compensator φ."""
    guide_lr: float = 1e-3
    """Guided-PO: Adam's step size for the compensator φ."""
    guide_epochs: int = 5
    """Guided-PO: Adam passes (of ``minibatches`` minibatches) over each rollout to fit φ."""
    guide_decay: float = 0.5
    """Guided-PO: φ_{k+1} is fitted to ``guide_decay · φ_k(s) + u_CBF``: what the filter stops
    correcting fades (by this factor per iteration), so φ holds only the corrections still
    needed and cannot take over the policy (1: eq (32)'s plain sum)."""
    guide_step: Literal["projected", "reward"] = "projected"
    """Guided-PO: how its RL part moves: by Projected-PO's step, eq (7)-(8), its condition at the
    compensated mean; or by eq (7)'s reward step alone, the natural-gradient step to the trust
    region δ (as Corollary 2's proof takes it, and as Cheng et al.'s TRPO with a CBF layer: the
    filter, not the RL step, keeps the input safe)."""

    def __post_init__(self):
        widths = "one or more widths ≥ 1"
        batch = self.n_envs * self.n_steps
        base.check_config(
            self,
            {
                "penalty": (self.penalty >= 0, "≥ 0"),
                "cost_limit": (self.cost_limit > 0, "> 0"),
                "lagrange_lr": (self.lagrange_lr > 0, "> 0"),
                "lagrange_init": (self.lagrange_init >= 0, "≥ 0"),
                "pid_gains": (len(self.pid_gains) == 3 and all(g >= 0 for g in self.pid_gains), "three gains ≥ 0"),
                "shield_margin": (self.shield_margin >= 0, "≥ 0"),
                "filter_refine": (self.filter_refine >= 0, "≥ 0"),
                "eval_every": (self.eval_every >= 1, "≥ 1"),
                "iterations": (self.iterations >= self.eval_every, f"≥ eval_every = {self.eval_every}"),
                "n_envs": (self.n_envs >= 1, "≥ 1"),
                "n_steps": (self.n_steps >= 1, "≥ 1"),
                "epochs": (self.epochs >= 1, "≥ 1"),
                "minibatches": (
                    self.minibatches >= 1 and batch % self.minibatches == 0,
                    f"a divisor of n_envs × n_steps = {batch}",
                ),
                "lr": (self.lr > 0, "> 0"),
                "gamma": (0 <= self.gamma < 1, "in [0, 1)"),
                "gae_lambda": (0 <= self.gae_lambda <= 1, "in [0, 1]"),
                "kl_target": (self.kl_target > 0, "> 0"),
                "kl_coef_min": (self.kl_coef_min >= 0, "≥ 0"),
                "kl_coef": (self.kl_coef >= self.kl_coef_min, f"≥ kl_coef_min = {self.kl_coef_min}"),
                "value_coef": (self.value_coef >= 0, "≥ 0"),
                "entropy_coef": (self.entropy_coef >= 0, "≥ 0"),
                "max_grad_norm": (self.max_grad_norm > 0, "> 0"),
                "hidden": (len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden), widths),
                "eval_episodes": (self.eval_episodes >= 1, "≥ 1"),
                "delta": (self.delta > 0, "> 0"),
                "cg_iters": (self.cg_iters >= 1, "≥ 1"),
                "cg_damping": (self.cg_damping >= 0, "≥ 0"),
                "guide_hidden": (len(self.guide_hidden) >= 1 and all(h >= 1 for h in self.guide_hidden), widths),
                "guide_lr": (self.guide_lr > 0, "> 0"),
                "guide_epochs": (self.guide_epochs >= 1, "≥ 1"),
                "guide_decay": (0 <= self.guide_decay <= 1, "in [0, 1]"),
                "constraint_reach": (0 < self.constraint_reach <= 1, "in (0, 1]"),
            },
        )
        check_literals(self)

    @property
    def n_evals(self) -> int:
        return self.iterations // self.eval_every

    @property
    def batch(self) -> int:
        return self.n_envs * self.n_steps

    @property
    def filtered(self) -> bool:
        """Whether executed inputs go through the CBF filter (``shield``, or Guided-PO)."""
        return self.shield or self.variant == "guided"

    @property
    def ppo_step(self) -> bool:
        """Whether the policy moves by PPO's Adam epochs (Penalized-PO, PPO-Lagrangian) rather than
        by a trust-region step (eq (7)-(8), CPO's, PCPO's)."""
        return self.variant in ("penalized", "lagrangian")

    @property
    def cbf_step(self) -> bool:
        """Whether the policy moves by the projected step of eq (7)-(8) (Projected- and Guided-PO;
        Guided-PO's ``guide_step="reward"``: by eq (7)'s reward step alone)."""
        return self.variant in ("projected", "guided")

    @property
    def cost_critic(self) -> bool:
        """Whether the learner has a cost critic (the baselines on the expected cost)."""
        return self.variant in ("lagrangian", "cpo", "pcpo")

    @property
    def needs_rows(self) -> bool:
        """Whether a rollout must record the CBF rows of its states (for the filter or for μ2)."""
        return self.filtered or self.cbf_step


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


# ----------------------------------------------------------------------------------------------
# what both drivers share: the learner, acting, the filter, the update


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


def _optimizer(config: Config) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.lr))


def _guide_optimizer(config: Config) -> optax.GradientTransformation:
    return optax.adam(config.guide_lr)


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
    if config.variant == "guided":
        guide = nets.mlp_init(k_g, (obs_dim, *config.guide_hidden, act_dim))
        # φ_0 = 0: nothing is compensated before the first correction is seen
        guide[-1] = jax.tree.map(jnp.zeros_like, guide[-1])
        guide_opt = _guide_optimizer(config).init(guide)
    normalizer = Normalizer(jnp.asarray(1e-4), jnp.zeros((obs_dim,)), jnp.ones((obs_dim,)))
    learner = Learner(
        params, _optimizer(config).init(params), normalizer, jnp.asarray(config.kl_coef), guide, guide_opt
    )
    if config.cost_critic:  # (its own key: the other variants' draws stay as they were)
        cost_value = nets.mlp_init(jax.random.fold_in(key, 3), (obs_dim, *config.hidden, 1))
        learner = learner._replace(cost_value=cost_value, cost_opt=_optimizer(config).init(cost_value))
    if config.variant == "lagrangian":
        lagrange = jnp.asarray(config.lagrange_init, jnp.float32)
        learner = learner._replace(lagrange=lagrange, lagrange_opt=_lagrange_state(config, lagrange))
    if config.reward_scale:
        stats = Normalizer(jnp.asarray(1e-4), jnp.zeros((1,)), jnp.ones((1,)))
        learner = learner._replace(return_stats=stats, return_acc=jnp.zeros((config.n_envs,)))
    return learner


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


def _policy(params: Params, normalizer: Normalizer, obs: Array) -> Array:
    return nets.mlp(params.policy, normalize(normalizer, obs))


def _value(params: Params, normalizer: Normalizer, obs: Array) -> Array:
    return nets.mlp(params.value, normalize(normalizer, obs))[..., 0]


def compensation(config: Config, learner: Learner, obs: Array) -> Array:
    """φ_k(s) of eq (32) (zero unless Guided-PO)."""
    if config.variant != "guided":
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
    mean = _policy(learner.params, learner.normalizer, obs)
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


class StepStats(NamedTuple):
    """What one policy update measured (the trust-region steps'; PPO's KL alone otherwise)."""

    kl: Array
    """The measured mean KL(π_old ‖ π_new) over the rollout's states."""
    lam: Array
    """λ of eq (36); PPO-Lagrangian's multiplier after the update; CPO's and PCPO's ν on the
    cost constraint; 0 for Penalized-PO."""
    case: Array
    """0: eq (36)'s step; 1: on the trust region's boundary; 2: a recovery step (see
    :func:`cbfrl.safety.projected_step`); CPO, PCPO: :attr:`cbfrl.safety.CostStep.case`."""
    alpha: Array
    """The fraction of the step the line search accepted (1 for Penalized-PO)."""
    condition_before: Array
    condition_after: Array
    """The measured expected CBF condition C(θ) before and after the update (CPO, PCPO: the cost
    constraint's value J_c − d before, and as the cost surrogate predicts it after)."""
    guide_norm: Array
    """Guided-PO: mean ‖φ_k+1(s)‖ on the rollout's states after the fit (0 otherwise)."""
    row_a_max: Array | float = 0.0
    row_b_max: Array | float = 0.0
    """The largest |A_jk| and |b_j| of the CBF rows the rollout recorded (0 without rows)."""
    policy_loss: Array | float = 0.0
    value_loss: Array | float = 0.0
    entropy: Array | float = 0.0
    """The update's losses on its rollout, at the parameters after it: PPO's clipped-free
    surrogate ``−E[r_θ Â]`` (Â normalised), the value loss ``E[(V − R)²]`` and the policy's
    entropy (the quantities SB3 logs as train/policy_gradient_loss, value_loss, entropy)."""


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
    """The largest λ of eq (36) in the block (before the trust region bounds the step)."""
    bounded: Array
    """Updates whose eq (36) step left the trust region and was put on its boundary."""
    recoveries: Array
    """Updates that took the recovery step (no step within δ met the linearised condition)."""
    reward_steps: Array
    """Updates that moved θ by a step with a reward part: not a recovery, and accepted (α > 0)."""
    alpha_min: Array
    """The smallest step fraction the line search accepted (0: a rejected step)."""
    condition_before: Array
    condition_after: Array
    """The measured expected CBF condition before the block's first and after its last update."""
    guide_norm: Array
    """Guided-PO: mean ‖φ_k(s)‖ of the compensator on the last rollout's states, after its fit."""
    row_a_max: Array
    row_b_max: Array
    """The largest |A_jk| and |b_j| of the CBF rows the block's rollouts recorded."""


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
    return StepSummary(
        kl=steps.kl[-1],
        kl_coef=kl_coef,
        kl_max=jnp.max(steps.kl),
        lam_max=jnp.max(steps.lam),
        bounded=jnp.sum(steps.case == 1),
        recoveries=jnp.sum(steps.case == 2),
        reward_steps=jnp.sum((steps.case != 2) & (steps.alpha > 0)),
        alpha_min=jnp.min(steps.alpha),
        condition_before=steps.condition_before[0],
        condition_after=steps.condition_after[-1],
        guide_norm=steps.guide_norm[-1],
        row_a_max=jnp.max(steps.row_a_max),
        row_b_max=jnp.max(steps.row_b_max),
    )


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
    reward_only = config.variant == "guided" and config.guide_step == "reward"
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
        return (
            policy_,
            log_std,
            StepStats(kl(theta), res.lam, res.case, jnp.ones(()), c0, condition(theta), jnp.zeros(())),
        )
    # the reward step alone is searched on the surrogate alone (TRPO's rule), the condition recorded
    searched = (lambda theta: jnp.zeros((), theta.dtype)) if reward_only else condition
    ls = safety.line_search(theta0, res.step, kl, surrogate, searched, config.delta, recovering=res.case == 2)
    theta = theta0 + ls.alpha * res.step
    policy_, log_std = unravel(theta)
    after = condition(theta) if reward_only else ls.condition
    return policy_, log_std, StepStats(ls.kl, res.lam, res.case, ls.alpha, c0, after, jnp.zeros(()))


def cost_policy_step(
    config: Config, params: Params, normalizer: Normalizer, batch: Batch, cost_adv: Array, excess: Array
) -> tuple[nets.Params, Array, StepStats]:
    """CPO's or PCPO's policy update (:func:`cbfrl.safety.cpo_step`, :func:`~cbfrl.safety.pcpo_step`,
    :func:`~cbfrl.safety.cost_line_search`) on the flat policy parameters θ: ``(policy, log σ, stats)``.

    * g = ∇θ E[ρ Â] (the surrogate advantage, Â normalised, as in Projected-PO);
    * b = ∇θ E[ρ Â_c], the cost surrogate: Â_c the cost critic's GAE, in the units of the cost per
      step (centred, not scaled), so that ``c + bᵀΔ`` predicts the rollout's cost per step after
      the step against the limit, ``c = J_c − d`` (``excess``);
    * H = ∇² E_s[KL(π_θᵏ ‖ π_θ)] + damping·I through Fisher-vector products, as in Projected-PO."""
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
    if config.variant == "cpo":
        res = safety.cpo_step(g, b, excess, hvp, config.delta, cg_iters=config.cg_iters)
    else:
        res = safety.pcpo_step(g, b, excess, hvp, config.delta, metric=config.metric, cg_iters=config.cg_iters)
    ls = safety.cost_line_search(
        theta0, res.step, kl, surrogate, cost, excess, config.delta, recovering=res.case == 2, kl_slack=1.5
    )
    policy_, log_std = unravel(theta0 + ls.alpha * res.step)
    stats = StepStats(ls.kl, res.nu, res.case, ls.alpha, excess, excess + ls.condition, jnp.zeros(()))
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


def _fit_guide(config: Config, learner: Learner, obs: Array, target: Array, key: Array):
    """φ_{k+1}(s) ≈ the rollout's ``guide_target``: ``guide_epochs`` Adam passes of least squares."""
    opt, n = _guide_optimizer(config), learner.normalizer
    return _fit(learner.guide, learner.guide_opt, opt, n, obs, target, config.guide_epochs, config.minibatches, key)


def _lagrange_state(config: Config, lagrange: Array):
    """The multiplier's update state: Adam's, or the PID's ``(I, J_c')`` (both start at 0)."""
    if config.lagrange_update == "pid":
        return (jnp.zeros((), jnp.float32), jnp.zeros((), jnp.float32))
    return optax.adam(config.lagrange_lr).init(lagrange)


def _lagrange_step(config: Config, learner: Learner, cost_rate: Array) -> tuple[Array, optax.OptState]:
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


def _cost_value(learner: Learner, obs: Array) -> Array:
    return nets.mlp(learner.cost_value, normalize(learner.normalizer, obs))[..., 0]


def _fit_cost_value(config: Config, learner: Learner, obs: Array, target: Array, key: Array):
    """PPO-Lagrangian's cost critic V_c(s) ≈ the cost returns, fitted like the reward critic
    (``epochs`` passes, its step size and clipping)."""
    net, state = learner.cost_value, learner.cost_opt
    return _fit(
        net, state, _optimizer(config), learner.normalizer, obs, target[:, None], config.epochs, config.minibatches, key
    )


class _StepInput(NamedTuple):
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


def _ppo_step_done(x: _StepInput, params: Params) -> tuple[Params, Any, Any, StepStats]:
    """Penalized-PO, PPO-Lagrangian: PPO's epochs moved the policy already (its KL is filled in
    by :func:`update`; λ is the multiplier, 0 for Penalized-PO)."""
    zero = jnp.zeros(())
    lam = x.lagrange if x.config.variant == "lagrangian" else zero
    step = StepStats(zero, lam, jnp.zeros((), jnp.int32), jnp.ones(()), zero, zero, zero)
    return params, x.learner.guide, x.learner.guide_opt, step


def _cbf_step(x: _StepInput, params: Params) -> tuple[Params, Any, Any, StepStats]:
    """Projected-PO: the policy moves by eq (7)-(8), (36) on the rollout's CBF rows."""
    c, n = x.learner, x.config.batch
    A = x.ro.A.reshape(n, *x.ro.A.shape[2:])
    b = x.ro.b.reshape(n, *x.ro.b.shape[2:])
    offset = compensation(x.config, c, x.flat.obs)
    policy, log_std, step = projected_policy_step(x.config, c.params, c.normalizer, x.flat, A, b, offset, x.lo, x.hi)
    return params._replace(policy=policy, log_std=log_std), c.guide, c.guide_opt, step


def _guided_step(x: _StepInput, params: Params) -> tuple[Params, Any, Any, StepStats]:
    """Guided-PO: Projected-PO's step for the RL part, then φ fitted to its new target (eq 32)."""
    params, _, _, step = _cbf_step(x, params)
    c, n = x.learner, x.config.batch
    guide, guide_opt = _fit_guide(x.config, c, x.flat.obs, x.ro.guide_target.reshape(n, -1), x.key)
    phi = nets.mlp(guide, normalize(c.normalizer, x.flat.obs))
    return params, guide, guide_opt, step._replace(guide_norm=jnp.mean(jnp.linalg.norm(phi, axis=-1)))


def _cost_step(x: _StepInput, params: Params) -> tuple[Params, Any, Any, StepStats]:
    """CPO, PCPO: one trust-region step on the linearised cost constraint ``c = J_c − d``."""
    c, n = x.learner, x.config.batch
    excess = jnp.mean(x.ro.cost) - x.config.cost_limit  # c = J_c − d, per step
    assert x.cost_adv is not None  # (the cost-critic variants)
    policy, log_std, step = cost_policy_step(x.config, c.params, c.normalizer, x.flat, x.cost_adv.reshape(n), excess)
    return params._replace(policy=policy, log_std=log_std), c.guide, c.guide_opt, step


POLICY_STEPS: dict[str, Callable[[_StepInput, Params], tuple[Params, Any, Any, StepStats]]] = {
    "penalized": _ppo_step_done,
    "lagrangian": _ppo_step_done,
    "projected": _cbf_step,
    "guided": _guided_step,
    "cpo": _cost_step,
    "pcpo": _cost_step,
}
"""Each variant's policy step after PPO's epochs: ``(params after the epochs) → (params, φ, φ's
optimiser state, what the step measured)``."""


def _learning_reward(config: Config, c: Learner, ro: Rollout) -> tuple[Array, Normalizer, Array]:
    """The reward the critic learns (Penalized-PO's ``r − λ·cost``), scaled by the running
    standard deviation of the discounted return where ``reward_scale``: ``(reward, return
    statistics, running returns)`` after this rollout."""
    reward = ro.reward - config.penalty * ro.cost if config.variant == "penalized" else ro.reward
    if not config.reward_scale:
        return reward, c.return_stats, c.return_acc
    # scaled by the statistics before this rollout, which then join them (as the observations')
    scale = jnp.sqrt(c.return_stats.var[0] + 1e-8)
    return_acc, seen = discounted_returns(c.return_acc, reward, ro.done * 1.0, config.gamma)
    return_stats = update_normalizer(c.return_stats, seen.reshape(-1, 1))
    return jnp.clip(reward / scale, -10.0, 10.0), return_stats, return_acc


def update(config: Config, learner: Learner, ro: Rollout, key: Array, lo, hi) -> tuple[Learner, StepStats]:
    """One update of the variant from one rollout, the input box ``[lo, hi]`` given for the
    condition's rows: ``(learner, what the update measured)``. PPO's epochs fit the value net
    (and move the policy in the PPO-step variants), then the variant's :data:`POLICY_STEPS`."""
    k_upd, k_guide = jax.random.split(key)
    optimizer = _optimizer(config)
    c = learner
    learn_reward, return_stats, return_acc = _learning_reward(config, c, ro)
    values = _value(c.params, c.normalizer, ro.obs)
    next_values = _value(c.params, c.normalizer, ro.next_obs)
    adv = gae(learn_reward, values, next_values, ro.terminal * 1.0, ro.done * 1.0, config.gamma, config.gae_lambda)
    returns = adv + values
    n = config.batch
    lagrange, lagrange_opt = c.lagrange, c.lagrange_opt
    cost_adv = cost_returns = None
    if config.cost_critic:
        cost_values = _cost_value(c, ro.obs)
        next_cost_values = _cost_value(c, ro.next_obs)
        cost_adv = gae(
            ro.cost, cost_values, next_cost_values, ro.terminal * 1.0, ro.done * 1.0, config.gamma, config.gae_lambda
        )
        cost_returns = (cost_adv + cost_values).reshape(n)
    if config.variant == "lagrangian":
        # the multiplier first, on this rollout's cost per step (OmniSafe's order), then the
        # policy's advantage (Â_r − λ Â_c) / (1 + λ) with the cost critic's GAE
        lagrange, lagrange_opt = _lagrange_step(config, c, jnp.mean(ro.cost))
        adv = (adv - lagrange * cost_adv) / (1 + lagrange)
    batch = Batch(ro.obs, ro.action, ro.logp, ro.mean, adv, returns)
    flat = jax.tree.map(lambda x: x.reshape(n, *x.shape[2:]), batch)

    def parts(params: Params, mb: Batch):
        mean = _policy(params, c.normalizer, mb.obs)
        ratio = jnp.exp(log_prob(mean, params.log_std, mb.action) - mb.logp)
        ad = (mb.adv - mb.adv.mean()) / (mb.adv.std() + 1e-8)
        kl = jnp.mean(gaussian_kl(mb.mean, c.params.log_std, mean, params.log_std))
        entropy = jnp.sum(params.log_std + 0.5 * jnp.log(2 * jnp.pi * jnp.e))
        v_loss = jnp.mean((_value(params, c.normalizer, mb.obs) - mb.returns) ** 2)
        return -jnp.mean(ratio * ad), v_loss, kl, entropy

    def loss_fn(params: Params, mb: Batch, beta):
        surrogate, v_loss, kl, entropy = parts(params, mb)
        if not config.ppo_step:  # the policy moves by the variant's own step; Adam fits V
            return config.value_coef * v_loss
        return surrogate + beta * kl + config.value_coef * v_loss - config.entropy_coef * entropy

    def epoch(carry, k):
        perm = jax.random.permutation(k, n).reshape(config.minibatches, -1)

        def minibatch(carry, idx):
            params, opt_state = carry
            grads = jax.grad(loss_fn)(params, jax.tree.map(lambda x: x[idx], flat), c.kl_coef)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), None

        return lax.scan(minibatch, carry, perm)[0], None

    (params, opt_state), _ = lax.scan(epoch, (c.params, c.opt_state), jax.random.split(k_upd, config.epochs))
    cost_value, cost_opt = c.cost_value, c.cost_opt
    if config.cost_critic:
        assert cost_returns is not None
        cost_value, cost_opt = _fit_cost_value(config, c, flat.obs, cost_returns, jax.random.fold_in(k_guide, 1))
    x = _StepInput(config, c, ro, flat, cost_adv, lagrange, jnp.asarray(lo), jnp.asarray(hi), k_guide)
    params, guide, guide_opt, step = POLICY_STEPS[config.variant](x, params)
    kl = jnp.mean(gaussian_kl(flat.mean, c.params.log_std, _policy(params, c.normalizer, flat.obs), params.log_std))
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
        params,
        opt_state,
        normalizer,
        beta,
        guide,
        guide_opt,
        cost_value,
        cost_opt,
        lagrange,
        lagrange_opt,
        return_stats,
        return_acc,
    )
    surrogate, v_loss, _, entropy = parts(params, flat)
    losses = {"policy_loss": surrogate, "value_loss": v_loss, "entropy": entropy}
    return learner, step._replace(kl=kl, **rows, **losses)


def block_keys(config: Config, key: Array) -> Array:
    """The ``[n_evals]`` keys of run ``key``'s blocks."""
    return base.block_keys(key, config.n_evals)
