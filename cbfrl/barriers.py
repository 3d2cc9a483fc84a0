"""Control barrier functions: barriers h(x) ≥ 0, control-affine models, and the CBF rows A u ≤ b.

A barrier is any JAX-traceable function ``h: (n,) → () or (k,)`` (several constraints at once),
with the safe set ``{x : h(x) ≥ 0}`` (eq 1-2). The CBF condition turns it into constraints that are
linear in the action, which reach the projector (:func:`cbfrl.project`) as rows ``A u ≤ b``:

* continuous time, ``ẋ = f(x) + g(x) u`` (eq 3-4):
  ``L_f h(x) + L_g h(x) u + κ(h(x)) ≥ 0``  →  ``A = −L_g h``, ``b = L_f h + κ(h)``;
* discrete time, ``x' = F(x) + G(x) u``:
  ``h(x') ≥ (1 − γ) h(x)``, linearised at the nominal next state ``x̄' = F(x) + G(x) ū``:
  ``h(x̄') + ∇h(x̄')ᵀ G(x)(u − ū) ≥ (1 − γ) h(x)``  →  ``A = −∇h(x̄')ᵀ G``,
  ``b = h(x̄') − ∇h(x̄')ᵀ G ū − (1 − γ) h(x)``; exact when h is affine in x.

Lie derivatives come from ``jax.jacfwd`` of h, never by hand. Every function takes states of shape
``(..., n)`` and maps over the leading dimensions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp

Array = jax.Array
BarrierFn = Callable[[Array], Array]


@dataclass(frozen=True)
class ControlAffine:
    """Continuous-time nominal model ``ẋ = f(x) + g(x) u``.

    ``f: (n,) → (n,)`` drift, ``g: (n,) → (n, d)`` input matrix, both for one state.
    """

    f: Callable[[Array], Array]
    g: Callable[[Array], Array]


@dataclass(frozen=True)
class DiscreteAffine:
    """Discrete-time nominal step model ``x_{t+1} = F(x_t) + G(x_t) u_t`` (eq 5).

    ``F: (n,) → (n,)``, ``G: (n,) → (n, d)``, both for one state.
    """

    F: Callable[[Array], Array]
    G: Callable[[Array], Array]


@dataclass(frozen=True)
class Linear:
    """Class-K function ``κ(h) = slope · h`` (slope > 0); the usual choice, and the default."""

    slope: float = 1.0

    def __post_init__(self):
        if not self.slope > 0:
            raise ValueError(f"Linear class-K slope must be > 0, got {self.slope}")

    def __call__(self, h: Array) -> Array:
        return self.slope * h


@dataclass(frozen=True)
class Power:
    """Class-K function ``κ(h) = slope · sign(h) |h|^power``: gentler far from the boundary
    (power < 1 reaches the boundary in finite time; power > 1 approaches it more slowly)."""

    slope: float = 1.0
    power: float = 3.0

    def __post_init__(self):
        if not (self.slope > 0 and self.power > 0):
            raise ValueError(f"Power class-K needs slope > 0 and power > 0, got {self.slope}, {self.power}")

    def __call__(self, h: Array) -> Array:
        return self.slope * jnp.sign(h) * jnp.abs(h) ** self.power


def _barrier_1d(h: BarrierFn) -> BarrierFn:
    return lambda x: jnp.atleast_1d(h(x))


def _over_states(fn, x: Array, *per_state: Array):
    """Apply a one-state function ``fn(x, *per_state)`` over the leading dimensions of
    ``x: (..., n)``; each ``per_state`` array ``(..., d)`` broadcasts against them."""
    lead = x.shape[:-1]
    args = [jnp.broadcast_to(a, (*lead, a.shape[-1])).reshape(-1, a.shape[-1]) for a in (x, *per_state)]
    out = jax.vmap(fn)(*args)
    return jax.tree.map(lambda y: y.reshape(*lead, *y.shape[1:]), out)


def _states(x) -> Array:
    x = jnp.asarray(x)
    if x.ndim < 1 or not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"x must be a float array of shape (..., n), got {x.dtype} {x.shape}")
    return x


def lie_derivatives(h: BarrierFn, model: ControlAffine, x: Array) -> tuple[Array, Array]:
    """``L_f h(x) = ∇h(x)ᵀ f(x)`` and ``L_g h(x) = ∇h(x)ᵀ g(x)`` by forward-mode autodiff.

    Shapes: ``x: (..., n)`` → ``L_f h: (..., k)``, ``L_g h: (..., k, d)`` for a barrier with k
    outputs (k = 1 for a scalar h).
    """
    if not isinstance(model, ControlAffine):
        raise TypeError(f"lie_derivatives needs a ControlAffine model, got {type(model).__name__}")
    h1 = _barrier_1d(h)

    def one(x):
        dh = jax.jacfwd(h1)(x)  # (k, n)
        return dh @ model.f(x), dh @ model.g(x)

    return _over_states(one, _states(x))


def cbf_rows(
    h: BarrierFn,
    model: ControlAffine | DiscreteAffine,
    x: Array,
    *,
    kappa: Callable[[Array], Array] = Linear(1.0),
    gamma: float = 1.0,
    u_nom: Array | None = None,
) -> tuple[Array, Array]:
    """The CBF condition at states x as rows ``A u ≤ b`` for :func:`cbfrl.project`.

    Args:
      h: barrier, ``(n,) → () or (k,)``; safe where every output is ≥ 0.
      model: :class:`ControlAffine` (continuous time, uses ``kappa``) or :class:`DiscreteAffine`
        (discrete time, uses ``gamma``).
      x: states, ``(..., n)``.
      kappa: class-K function of the continuous-time condition (eq 4).
      gamma: decay rate γ ∈ (0, 1] of the discrete-time condition ``h(x') ≥ (1 − γ) h(x)``.
      u_nom: linearisation point ū of the discrete-time condition, ``(d,)`` or ``(..., d)``
        (default 0); irrelevant when h is affine in x.

    Returns:
      ``A: (..., k, d)`` and ``b: (..., k)``.
    """
    h1 = _barrier_1d(h)
    x = _states(x)
    if isinstance(model, ControlAffine):

        def one(x):
            dh = jax.jacfwd(h1)(x)
            hx = h1(x)
            return -(dh @ model.g(x)), dh @ model.f(x) + kappa(hx)

        return _over_states(one, x)
    if isinstance(model, DiscreteAffine):
        if not 0 < gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {gamma}")

        def one_step(x, u_bar):
            Gx = model.G(x)
            x_next = model.F(x) + Gx @ u_bar
            h_next, dh = h1(x_next), jax.jacfwd(h1)(x_next)
            dhG = dh @ Gx  # (k, d)
            return -dhG, h_next - dhG @ u_bar - (1 - gamma) * h1(x)

        d = jax.eval_shape(model.G, jax.ShapeDtypeStruct(x.shape[-1:], x.dtype)).shape[-1]
        u_bar = jnp.zeros((d,), x.dtype) if u_nom is None else jnp.asarray(u_nom, x.dtype)
        if u_bar.shape[-1] != d:
            raise ValueError(f"u_nom must have shape (..., {d}), got {u_bar.shape}")
        return _over_states(one_step, x, u_bar)
    raise TypeError(f"model must be ControlAffine or DiscreteAffine, got {type(model).__name__}")
