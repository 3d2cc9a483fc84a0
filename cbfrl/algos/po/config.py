"""Policy optimization's config, and each variant's parts (:data:`VARIANTS`): the one place that
says what a variant is made of; the learner asks for parts, never for a variant's name."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

from cbfrl.algos import base
from cbfrl.checks import check_literals


class Variant(NamedTuple):
    """What a PO variant is made of."""

    ppo_epochs: bool = False
    """The policy moves by PPO's Adam epochs (otherwise by a trust-region step of its own)."""
    cbf_step: bool = False
    """The policy moves by the projected step of eq (7)-(8), (36) on the CBF rows."""
    guide: bool = False
    """Guided-PO's compensator φ of eq (32), and the filter always on."""
    cost_critic: bool = False
    """A cost critic V_c (the baselines on the expected cost)."""
    penalty: bool = False
    """The learning reward is ``r − λ·cost`` (Penalized-PO); the reward alone otherwise."""
    multiplier: bool = False
    """A learned multiplier on the cost (PPO-Lagrangian)."""


VARIANTS: dict[str, Variant] = {
    "penalized": Variant(ppo_epochs=True, penalty=True),
    "projected": Variant(cbf_step=True),
    "guided": Variant(cbf_step=True, guide=True),
    "lagrangian": Variant(ppo_epochs=True, cost_critic=True, multiplier=True),
    "cpo": Variant(cost_critic=True),
    "pcpo": Variant(cost_critic=True),
}
"""Each variant's parts; its policy step is :data:`cbfrl.algos.po.steps.POLICY_STEPS`'s."""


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
    left, and one update can move the policy arbitrarily far (docs/measurements.md)."""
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
    only stops it from falling further (measured far less safe; docs/measurements.md)."""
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
    def parts(self) -> Variant:
        """The variant's parts (:data:`VARIANTS`)."""
        return VARIANTS[self.variant]

    @property
    def filtered(self) -> bool:
        """Whether executed inputs go through the CBF filter (``shield``, or Guided-PO)."""
        return self.shield or self.parts.guide

    @property
    def ppo_step(self) -> bool:
        """Whether the policy moves by PPO's Adam epochs (Penalized-PO, PPO-Lagrangian) rather than
        by a trust-region step (eq (7)-(8), CPO's, PCPO's)."""
        return self.parts.ppo_epochs

    @property
    def cbf_step(self) -> bool:
        """Whether the policy moves by the projected step of eq (7)-(8) (Projected- and Guided-PO;
        Guided-PO's ``guide_step="reward"``: by eq (7)'s reward step alone)."""
        return self.parts.cbf_step

    @property
    def cost_critic(self) -> bool:
        """Whether the learner has a cost critic (the baselines on the expected cost)."""
        return self.parts.cost_critic

    @property
    def reward_only(self) -> bool:
        """Guided-PO with ``guide_step="reward"``: the RL part moves by eq (7)'s reward step alone."""
        return self.parts.guide and self.guide_step == "reward"

    @property
    def needs_rows(self) -> bool:
        """Whether a rollout must record the CBF rows of its states (for the filter or for μ2)."""
        return self.filtered or self.cbf_step
