"""Projection in policy-parameter space (§3.2, eq 7-8, Appendix C, eq 36).

One policy update in two steps, each linearised at the current parameters θᵏ with
``Δ = θ − θᵏ``, the surrogate-advantage gradient μ1, the gradient μ2 of the expected CBF condition
``E_{s∼d, a∼πθ}[L_f h(s) + L_g h(s) a]`` and the KL Hessian (Fisher matrix) H:

* reward step (7) / (C1): ``max μ1ᵀΔ  s.t.  ½ ΔᵀHΔ ≤ δ``
  → ``Δ½ = √(2δ / μ1ᵀH⁻¹μ1) · H⁻¹μ1`` (the natural gradient scaled to the trust region);
* projection (8) / (C2): ``min ½ (Δ − Δ½)ᵀH(Δ − Δ½)  s.t.  c + μ2ᵀΔ ≥ 0``
  → ``Δ = Δ½ + λ H⁻¹μ2``,  ``λ = max(0, −(c + μ2ᵀΔ½) / μ2ᵀH⁻¹μ2)``.

With c = 0 this is the paper's eq (36). (The intermediate lines of Appendix C have two slips that
eq (36) does not: (C5) writes the trust-region scale inverted, and the first line of (C8) moves
against H⁻¹μ2; the KKT conditions (C4), (C7) give the forms above.) ``constraint=c`` keeps the
constraint's current value, as PCPO does (Yang et al. 2020), so a currently violated constraint
is pulled back towards feasibility; ``metric="l2"`` projects in the Euclidean norm instead of H's.

H⁻¹v comes from conjugate gradient on Hessian-vector products (:func:`kl_hvp`), never from H
itself. The natural gradient is CG's solution x = H⁻¹μ1 used as it is; a widely copied PCPO
implementation multiplies by H instead, which quietly turns the step into a plain-gradient one.

When θᵏ is feasible (c ≥ 0), the projection is onto a convex set that contains Δ = 0, so it
cannot lengthen the step in the H-norm: ``½ ΔᵀHΔ ≤ ½ Δ½ᵀHΔ½ = δ``, Lemma 4's bound (26) in the
quadratic model (exact for the KL when H is exact and the metric is "kl").

When θᵏ violates the condition (c < 0) the projection of (C2) can leave the trust region by any
amount (λ grows with |c|). The step is then the solution of (C2) with the trust region kept,
``min ½ (Δ − Δ½)ᵀH(Δ − Δ½)  s.t.  c + μ2ᵀΔ ≥ 0,  ½ ΔᵀHΔ ≤ δ``, in closed form. In the whitened
coordinates z = H^½Δ the reward step lies on the sphere ‖z‖² = 2δ and outside the half-space, so
the solution lies on the circle where the sphere meets the constraint's hyperplane:

* ``Δ = −(c / μ2ᵀH⁻¹μ2) H⁻¹μ2 + r · w / ‖w‖_H``, ``w = Δ½ − (μ2ᵀΔ½ / μ2ᵀH⁻¹μ2) H⁻¹μ2``,
  ``r² = 2δ − c² / μ2ᵀH⁻¹μ2`` (the circle's point nearest Δ½);
* where the hyperplane misses the trust region (``c² > 2δ μ2ᵀH⁻¹μ2``), no step within δ reaches
  the condition and the step is CPO's recovery (Achiam et al. 2017, §6.3):
  ``Δ = √(2δ / μ2ᵀH⁻¹μ2) · H⁻¹μ2``, the step of KL δ that most improves it.

Either way ``½ ΔᵀHΔ ≤ δ``, whatever c is. :func:`line_search` then checks the step on the measured
KL and the measured surrogate and condition, which the quadratic and linear models only
approximate.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

Array = jax.Array


def conjugate_gradient(hvp: Callable[[Array], Array], g: Array, iters: int = 15, tol: float = 1e-10) -> Array:
    """x ≈ H⁻¹g for a symmetric positive definite H given as ``hvp(v) = H v``: at most ``iters``
    steps of conjugate gradient from x = 0, stopping once ‖r‖² ≤ tol·‖g‖² (exact in n steps in
    exact arithmetic for n parameters)."""
    if iters < 1:
        raise ValueError(f"iters must be ≥ 1, got {iters}")
    g = jnp.asarray(g)
    if g.ndim != 1:
        raise ValueError(f"g must be a flat vector, got shape {g.shape}")
    stop = tol * jnp.vdot(g, g)

    def body(c):
        i, x, r, p, rr = c
        hp = hvp(p)
        alpha = rr / jnp.maximum(jnp.vdot(p, hp), jnp.finfo(g.dtype).tiny)
        x, r = x + alpha * p, r - alpha * hp
        rr_new = jnp.vdot(r, r)
        return i + 1, x, r, r + (rr_new / rr) * p, rr_new

    def go_on(c):
        i, _, _, _, rr = c
        return (i < iters) & (rr > stop)

    init = (0, jnp.zeros_like(g), g, g, jnp.vdot(g, g))
    return lax.while_loop(go_on, body, init)[1]


def kl_hvp(kl: Callable[[Array], Array], theta: Array, damping: float = 0.0) -> Callable[[Array], Array]:
    """``v ↦ (∇²KL(θ) + damping·I) v``: the Fisher-vector product of a policy, from ``kl(θ')`` =
    the mean KL divergence between the policy at θ (held fixed inside ``kl``) and at θ', by
    forward-over-reverse autodiff at θ' = θ (no matrix is formed). Damping keeps CG well posed
    when the sampled Fisher matrix is singular."""
    if damping < 0:
        raise ValueError(f"damping must be ≥ 0, got {damping}")
    grad = jax.grad(kl)
    return lambda v: jax.jvp(grad, (theta,), (v,))[1] + damping * v


class ProjectedStep(NamedTuple):
    step: Array
    """Δ = θᵏ⁺¹ − θᵏ, the update to apply."""
    reward_step: Array
    """Δ½ = θᵏ⁺½ − θᵏ, the trust-region reward step (7) alone."""
    lam: Array
    """λ ≥ 0 of (C7), the projection's multiplier (before the trust region is applied): zero when
    the reward step already satisfies the constraint."""
    kl: Array
    """½ ΔᵀHΔ, the step's KL divergence in the quadratic model (≤ δ)."""
    constraint: Array
    """c + μ2ᵀΔ, the linearised constraint after the step (≥ 0 up to CG's accuracy unless
    ``case`` is 2 or ``reach`` < 1 relaxed c)."""
    case: Array
    """0: the projection of (C2) (eq 36) lies in the trust region; 1: it did not, and the step is
    the nearest point of the trust region's boundary that satisfies the constraint; 2: no step
    within δ satisfies it, and the step is the recovery along H⁻¹μ2."""


def projected_step(
    mu1: Array,
    mu2: Array,
    hvp: Callable[[Array], Array],
    delta: float,
    *,
    constraint: Array | float | None = None,
    reach: float = 1.0,
    metric: Literal["kl", "l2"] = "kl",
    cg_iters: int = 15,
    cg_tol: float = 1e-10,
) -> ProjectedStep:
    """The two-step update of eq (7)-(8) in closed form (eq 36), kept inside the trust region
    (see the module docstring).

    ``mu1``, ``mu2``: flat gradients of the surrogate advantage and of the expected CBF condition
    at θᵏ; ``hvp``: ``v ↦ H v`` (e.g. :func:`kl_hvp`); ``delta``: the trust region δ > 0;
    ``constraint``: the condition's current value c (None: the paper's c = 0); ``reach``: in
    (0, 1], the share of a step of KL δ that a violated condition may ask for: c is taken as
    ``max(c, −reach √(2δ μ2ᵀH⁻¹μ2))`` (the most a step within δ can raise the linearised
    condition is ``√(2δ μ2ᵀH⁻¹μ2)``), so with reach < 1 the hyperplane always cuts the trust
    region and the step keeps a reward part of radius ``√(2δ (1 − reach²))`` on it (case 0 or 1,
    never the recovery); 1 asks for all of it (PCPO's c as it is); ``metric``: "kl"
    projects in H's norm, "l2" in the Euclidean one (the reward step and the trust region use H
    either way; an "l2" projection that leaves the trust region is replaced by the bounded "kl"
    step). A zero μ1 gives a zero reward step and a zero μ2 no projection. ``cg_iters``,
    ``cg_tol``: see :func:`conjugate_gradient`. Jittable (``hvp`` and the options static)."""
    mu1, mu2 = jnp.asarray(mu1), jnp.asarray(mu2)
    if mu1.ndim != 1 or mu1.shape != mu2.shape:
        raise ValueError(f"mu1 and mu2 must be flat vectors of one length, got {mu1.shape} and {mu2.shape}")
    if isinstance(delta, int | float) and not delta > 0:  # (a traced δ cannot be checked)
        raise ValueError(f"delta must be > 0, got {delta}")
    if metric not in ("kl", "l2"):
        raise ValueError(f"metric must be kl or l2, got {metric!r}")
    if not 0 < reach <= 1:
        raise ValueError(f"reach must be in (0, 1], got {reach}")
    tiny = jnp.finfo(mu1.dtype).tiny
    x1 = conjugate_gradient(hvp, mu1, cg_iters, cg_tol)  # H⁻¹μ1: the natural gradient
    g1 = jnp.vdot(mu1, x1)
    reward_step = jnp.where(g1 > tiny, jnp.sqrt(2 * delta / jnp.maximum(g1, tiny)), 0.0) * x1
    c = jnp.zeros((), mu1.dtype) if constraint is None else jnp.asarray(constraint, mu1.dtype)
    x2 = conjugate_gradient(hvp, mu2, cg_iters, cg_tol)  # H⁻¹μ2
    g2 = jnp.vdot(mu2, x2)
    c_now = c
    if reach < 1:  # ask for at most `reach` of what a step within δ can deliver
        c = jnp.maximum(c, -reach * jnp.sqrt(2 * delta * jnp.maximum(g2, 0.0)))
    m2, gm = (x2, g2) if metric == "kl" else (mu2, jnp.vdot(mu2, mu2))  # M⁻¹μ2, μ2ᵀM⁻¹μ2
    s = jnp.vdot(mu2, reward_step)
    lam = jnp.where(gm > tiny, jnp.maximum(0.0, -(c + s) / jnp.maximum(gm, tiny)), 0.0)
    projected = reward_step + lam * m2
    half_kl = lambda v: 0.5 * jnp.vdot(v, hvp(v))  # noqa: E731
    inside = half_kl(projected) <= delta * (1 + 1e-6)
    # the trust region's boundary circle on the hyperplane c + μ2ᵀΔ = 0, and the recovery step
    g2_ = jnp.maximum(g2, tiny)
    w = reward_step - (s / g2_) * x2
    w_norm2 = 2 * half_kl(w)
    r2 = 2 * delta - c**2 / g2_
    along = jnp.where(w_norm2 > tiny, jnp.sqrt(jnp.maximum(r2, 0.0) / jnp.maximum(w_norm2, tiny)), 0.0)
    circle = -(c / g2_) * x2 + along * w
    recovery = jnp.sqrt(2 * delta / g2_) * x2
    case = jnp.where(inside | (g2 <= tiny), 0, jnp.where(r2 >= 0, 1, 2))
    step = jnp.where(case == 0, projected, jnp.where(case == 1, circle, recovery))
    return ProjectedStep(step, reward_step, lam, half_kl(step), c_now + jnp.vdot(mu2, step), case)


class LineSearch(NamedTuple):
    alpha: Array
    """The accepted fraction of the step (0 when none was accepted: θ stays)."""
    kl: Array
    """The measured KL(π_θᵏ ‖ π_θᵏ⁺αΔ)."""
    surrogate: Array
    """The measured surrogate's change L(θᵏ + αΔ) − L(θᵏ)."""
    condition: Array
    """The measured condition after the step, C(θᵏ + αΔ)."""
    backtracks: Array
    """How many fractions were rejected before ``alpha``."""


def _check_search(shrink: float, max_backtracks: int, kl_slack: float) -> None:
    if not 0 < shrink < 1 or max_backtracks < 0 or not kl_slack >= 1:
        raise ValueError(
            f"need 0 < shrink < 1, max_backtracks ≥ 0, kl_slack ≥ 1; got {shrink}, {max_backtracks}, {kl_slack}"
        )


def line_search(
    theta: Array,
    step: Array,
    kl: Callable[[Array], Array],
    surrogate: Callable[[Array], Array],
    condition: Callable[[Array], Array],
    delta: float,
    *,
    recovering: Array | bool = False,
    kl_slack: float = 1.5,
    shrink: float = 0.5,
    max_backtracks: int = 10,
) -> LineSearch:
    """Backtracking on the measured functions, as TRPO and CPO do: the first α in
    ``1, shrink, shrink², …`` (at most ``max_backtracks`` shrinks) whose θ = θᵏ + αΔ has

    * ``kl(θ) ≤ kl_slack · δ`` (the measured mean KL, not its quadratic model);
    * not both worse: ``surrogate(θ) ≥ surrogate(θᵏ)`` or ``condition(θ) > condition(θᵏ)`` (the
      projection trades surrogate for safety by design, and a step that costs some condition
      for reward is left to the next projection, which keeps the condition's current value);
    * when ``recovering``: ``condition(θ) > condition(θᵏ)`` (a recovery step is taken for the
      condition alone, as in CPO).

    (Also requiring ``condition(θ) ≥ min(condition(θᵏ), 0)``, CPO's rule, rejected nearly every
    step towards hopping on Hopper: its Projected- and Guided-PO stood still, NER 0.15.)

    None accepted: α = 0 (θ stays). ``kl``, ``surrogate`` and ``condition`` map flat parameters to
    scalars; ``kl(θᵏ) = 0``. Jittable."""
    _check_search(shrink, max_backtracks, kl_slack)
    surr0, cond0 = surrogate(theta), condition(theta)

    def accept(alpha):
        t = theta + alpha * step
        k, gain, cond = kl(t), surrogate(t) - surr0, condition(t)
        better = cond > cond0
        ok = (k <= kl_slack * delta) & jnp.where(recovering, better, (gain >= 0) | better)
        return ok, k, gain, cond

    return _backtrack(step, accept, shrink, max_backtracks, cond0)


def _backtrack(step: Array, accept: Callable, shrink: float, max_backtracks: int, third0: Array) -> LineSearch:
    """The loop both line searches share: the first α in ``1, shrink, …`` (at most
    ``max_backtracks`` shrinks) for which ``accept(α) -> (ok, kl, gain, third)`` says ok. None
    accepted: α = 0, and θᵏ's own values (KL 0, gain 0, ``third0``)."""

    def body(c):
        i = c[0]
        alpha = shrink ** i.astype(step.dtype)
        ok, k, gain, third = accept(alpha)
        return i + 1, ok, jnp.where(ok, alpha, 0.0), k, gain, third

    zero = jnp.zeros((), step.dtype)
    init = (jnp.zeros((), jnp.int32), jnp.array(False), zero, zero, zero, third0)
    i, ok, alpha, k, gain, third = lax.while_loop(lambda c: ~c[1] & (c[0] <= max_backtracks), body, init)
    return LineSearch(alpha, jnp.where(ok, k, 0.0), jnp.where(ok, gain, 0.0), jnp.where(ok, third, third0), i - ok)


# ----------------------------------------------------------------------------------------------
# the standard safe-RL steps on an expected cost: CPO and PCPO


class CostStep(NamedTuple):
    """A CPO or PCPO update on the linearised cost constraint ``c + bᵀΔ ≤ 0``."""

    step: Array
    """Δ = θᵏ⁺¹ − θᵏ."""
    nu: Array
    """The multiplier ν ≥ 0 of the cost constraint (0 when it does not bind)."""
    kl: Array
    """½ ΔᵀHΔ, the step's KL in the quadratic model."""
    cost: Array
    """c + bᵀΔ, the linearised constraint after the step (≤ 0 unless ``case`` is 2)."""
    case: Array
    """0: the constraint does not bind (TRPO's step; PCPO: the reward step needed no projection);
    1: it binds (CPO: the dual solution; PCPO: the projection moved the step); 2: no step within
    δ satisfies it, and the step is the recovery ``−√(2δ / bᵀH⁻¹b) H⁻¹b`` (CPO only)."""


def cpo_step(
    g: Array, b: Array, c: Array | float, hvp: Callable[[Array], Array], delta: float, *, cg_iters: int = 15
) -> CostStep:
    """CPO's step (Achiam et al. 2017, §6.2): ``max gᵀΔ  s.t.  ½ ΔᵀHΔ ≤ δ,  c + bᵀΔ ≤ 0`` in
    closed form by its dual, ``c = J_C(πᵏ) − d`` the constraint's current value and b the
    gradient of the cost surrogate.

    With ``q = gᵀH⁻¹g``, ``r = gᵀH⁻¹b``, ``s = bᵀH⁻¹b``, the dual minimises
    ``D(λ, ν) = (q − 2νr + ν²s) / 2λ + λδ − νc`` over λ > 0, ν ≥ 0, whose ν is
    ``max(0, (λc + r) / s)``; on the part where it is positive ``D = A / 2λ + λB / 2 − rc / s``
    (``A = q − r²/s``, ``B = 2δ − c²/s``, least at ``λ = √(A/B)``), elsewhere ``D = q / 2λ + λδ``
    (least at ``√(q / 2δ)``); λ* is the better of the two minimisers clipped to their parts, and
    ``Δ = H⁻¹(g − ν* b) / λ*``. Where the trust region holds no feasible point (c > 0 and
    B < 0) the step is the recovery (:class:`CostStep`); where TRPO's step ``√(2δ/q) H⁻¹g``
    meets the constraint (always when c < 0 and B < 0) or b is zero, that step.

    (Write-ups differ in the signs of r and c in ν*; this is the dual's stationary point for the
    constraint as written here, and the tests check the step against a dense solve and the KKT
    conditions on an explicit H.) Jittable."""
    g, b = jnp.asarray(g), jnp.asarray(b)
    if g.ndim != 1 or g.shape != b.shape:
        raise ValueError(f"g and b must be flat vectors of one length, got {g.shape} and {b.shape}")
    if isinstance(delta, int | float) and not delta > 0:
        raise ValueError(f"delta must be > 0, got {delta}")
    tiny = jnp.finfo(g.dtype).tiny
    eps = jnp.finfo(g.dtype).eps
    c = jnp.asarray(c, g.dtype)
    x, p = conjugate_gradient(hvp, g, cg_iters), conjugate_gradient(hvp, b, cg_iters)  # H⁻¹g, H⁻¹b
    q, r, s = jnp.vdot(g, x), jnp.vdot(g, p), jnp.vdot(b, p)
    s_ = jnp.maximum(s, tiny)
    q_ = jnp.maximum(q, tiny)
    trpo = jnp.sqrt(2 * delta / q_) * x
    A, B = jnp.maximum(q - r**2 / s_, 0.0), 2 * delta - c**2 / s_
    # the two parts of λ > 0: where λc + r > 0 (ν > 0) and where it is ≤ 0 (ν = 0)
    edge = jnp.where(jnp.abs(c) > tiny, -r / jnp.where(jnp.abs(c) > tiny, c, 1.0), jnp.inf)
    small = jnp.maximum(edge, 0.0)  # for c > 0: ν > 0 above the edge; for c < 0: below it
    inf = jnp.asarray(jnp.inf, g.dtype)
    lam_a = jnp.sqrt(A / jnp.maximum(B, tiny))
    lam_b = jnp.sqrt(q_ / (2 * delta))
    lo_a, hi_a = jnp.where(c > 0, small, 0.0), jnp.where(c > 0, inf, jnp.where(c < 0, small, inf))
    lo_b, hi_b = jnp.where(c > 0, 0.0, jnp.where(c < 0, small, 0.0)), jnp.where(c > 0, small, inf)
    # c = 0: ν > 0 everywhere when r > 0, nowhere when r ≤ 0
    a_empty = jnp.where(c == 0, r <= 0, hi_a <= lo_a)
    b_empty = jnp.where(c == 0, r > 0, hi_b < lo_b)
    la = jnp.clip(lam_a, jnp.maximum(lo_a, eps), hi_a)
    lb = jnp.clip(lam_b, jnp.maximum(lo_b, eps), hi_b)
    d_a = jnp.where(a_empty, inf, A / (2 * la) + la * B / 2 - r * c / s_)
    d_b = jnp.where(b_empty, inf, q / (2 * lb) + lb * delta)
    lam = jnp.where(d_a <= d_b, la, lb)
    nu = jnp.maximum(0.0, (lam * c + r) / s_)
    dual = (x - nu * p) / lam
    recovery = -jnp.sqrt(2 * delta / s_) * p
    no_cost = s <= tiny
    infeasible = (c > 0) & (B < 0) & ~no_cost
    free = no_cost | (c + jnp.vdot(b, trpo) <= 0)  # TRPO's step is feasible, so optimal
    case = jnp.where(infeasible, 2, jnp.where(free, 0, 1))
    step = jnp.where(case == 2, recovery, jnp.where(case == 0, trpo, dual))
    nu = jnp.where(case == 1, nu, 0.0)
    return CostStep(step, nu, 0.5 * jnp.vdot(step, hvp(step)), c + jnp.vdot(b, step), case)


def pcpo_step(
    g: Array,
    b: Array,
    c: Array | float,
    hvp: Callable[[Array], Array],
    delta: float,
    *,
    metric: Literal["kl", "l2"] = "kl",
    cg_iters: int = 15,
) -> CostStep:
    """PCPO's step (Yang et al. 2020, eq 6-8): the reward step to the trust region,
    ``Δ½ = √(2δ / gᵀH⁻¹g) H⁻¹g``, then its projection onto the linearised cost set
    ``{Δ : c + bᵀΔ ≤ 0}`` in the norm of L (H for ``metric="kl"``, I for "l2"):
    ``Δ = Δ½ − max(0, (c + bᵀΔ½) / bᵀL⁻¹b) L⁻¹b``. H⁻¹v by CG, used as it is (PCPO's widely
    copied code multiplies by H where H⁻¹ is meant). The projection may leave the trust region
    when c > 0: PCPO takes it so (the line search measures the KL). Jittable."""
    g, b = jnp.asarray(g), jnp.asarray(b)
    if g.ndim != 1 or g.shape != b.shape:
        raise ValueError(f"g and b must be flat vectors of one length, got {g.shape} and {b.shape}")
    if isinstance(delta, int | float) and not delta > 0:
        raise ValueError(f"delta must be > 0, got {delta}")
    if metric not in ("kl", "l2"):
        raise ValueError(f"metric must be kl or l2, got {metric!r}")
    tiny = jnp.finfo(g.dtype).tiny
    c = jnp.asarray(c, g.dtype)
    x = conjugate_gradient(hvp, g, cg_iters)
    q = jnp.vdot(g, x)
    reward_step = jnp.where(q > tiny, jnp.sqrt(2 * delta / jnp.maximum(q, tiny)), 0.0) * x
    p = conjugate_gradient(hvp, b, cg_iters) if metric == "kl" else b  # L⁻¹b
    s = jnp.vdot(b, p)
    nu = jnp.where(s > tiny, jnp.maximum(0.0, (c + jnp.vdot(b, reward_step)) / jnp.maximum(s, tiny)), 0.0)
    step = reward_step - nu * p
    return CostStep(step, nu, 0.5 * jnp.vdot(step, hvp(step)), c + jnp.vdot(b, step), (nu > 0).astype(jnp.int32))


def cost_line_search(
    theta: Array,
    step: Array,
    kl: Callable[[Array], Array],
    surrogate: Callable[[Array], Array],
    cost: Callable[[Array], Array],
    c: Array,
    delta: float,
    *,
    recovering: Array | bool = False,
    kl_slack: float = 1.0,
    shrink: float = 0.8,
    max_backtracks: int = 15,
) -> LineSearch:
    """CPO's backtracking (Achiam et al. 2017, §6.3; used here for PCPO's step too): the
    first α in ``1, shrink, …`` whose θ = θᵏ + αΔ has ``kl(θ) ≤ kl_slack·δ``, a cost surrogate
    change ``cost(θ) − cost(θᵏ) ≤ max(−c, 0)`` (inside the limit; a violated one must not grow),
    and, unless ``recovering``, a surrogate that does not fall. None accepted: α = 0. The
    returned ``condition`` is the cost surrogate's change at the accepted θ."""
    _check_search(shrink, max_backtracks, kl_slack)
    surr0, cost0 = surrogate(theta), cost(theta)
    allowed = jnp.maximum(-c, 0.0)

    def accept(alpha):
        t = theta + alpha * step
        k, gain, rise = kl(t), surrogate(t) - surr0, cost(t) - cost0
        ok = (k <= kl_slack * delta) & (rise <= allowed) & (recovering | (gain >= 0))
        return ok, k, gain, rise

    return _backtrack(step, accept, shrink, max_backtracks, jnp.zeros((), step.dtype))
