"""A differentiable safety layer: the projection inside the policy, trained through it.

The policy is ``π(s) = project(μθ(s), A(s), b(s), lo, hi)``: a network's proposal, projected
onto the CBF rows of the state (OptLayer, BarrierNet). Every input it outputs meets the
discrete-time CBF condition, in training and deployed, and ``jax.grad`` reaches θ through the
projection (its derivative at the active set, with respect to the proposal and to the rows,
which depend on the state). Here it is trained by the gradient of a smooth objective along
simulated trajectories of continuous-force CartPole (``cbfrl.envs.control``; its Euler step is
differentiable and affine in the force, so its rows are exact), the objective rewarding an
upright pole near the centre over a 100-step horizon from random starts. It is then evaluated
on the task itself (500 steps, NER and cost), beside the paper's Projected- and Guided-PO on the
same task (which learn from samples alone; the layer's training differentiates the simulator, so
this is a demonstration, not a race)::

    python examples/safety_layer.py            # about 30 s on 2 cores
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import cbfrl
import cbfrl.envs.base
from cbfrl import metrics, nets
from cbfrl.envs import control

TASK = control.cart_pole(position_band=False)  # the angle rows: feasible along trajectories
LO, HI = control.input_bounds(TASK)
MARGIN = 1e-4
"""The rows' tightening, in units of h (as training's ``shield_margin``)."""


def policy(params, state):
    """The safe input at ``state``: the network's proposal projected onto the state's CBF rows
    (linearised at the proposal, exact here) and the force's bounds."""
    proposal = HI * jnp.tanh(nets.mlp(params, state))
    A, b = control.cbf_rows(TASK, state, proposal[0])
    # (tightened by a margin: a policy that rides the boundary would land on it to rounding)
    return cbfrl.project(proposal, A, b - MARGIN, LO, HI).u


def rollout(params, state, horizon: int):
    """The states of ``horizon`` steps of the policy from ``state`` (the true Euler dynamics)."""

    def step(s, _):
        s = TASK.step_u(TASK.params, s, policy(params, s)[0])
        return s, s

    return jax.lax.scan(step, state, None, length=horizon)[1]


def objective(params, starts, horizon: int):
    """A smooth stand-in for "stay up and centred": ``−mean (θ/θ_max)² + (x/x_max)²``."""
    states = jax.vmap(lambda s: rollout(params, s, horizon))(starts)
    angle = states[..., 2] / control.CART_POLE_THETA_MAX
    position = states[..., 0] / control.CART_POLE_X_MAX
    return -jnp.mean(angle**2 + position**2 + 0.1 * states[..., 1] ** 2)


def train(updates: int = 200, batch: int = 32, horizon: int = 100, seed: int = 0, lr: float = 3e-3):
    """θ by Adam on the objective's gradient through the layer: ``(params, objective per update)``.
    The objective stays near its start for about 100 updates and then rises within some 30."""
    key = jax.random.key(seed)
    params = nets.mlp_init(jax.random.fold_in(key, 0), (TASK.obs_dim, 32, 32, 1))
    opt = optax.adam(lr)
    opt_state = opt.init(params)

    @jax.jit
    def update(params, opt_state, k):
        starts = jax.vmap(TASK.reset)(jax.random.split(k, batch))
        value, grads = jax.value_and_grad(objective)(params, starts, horizon)
        steps, opt_state = opt.update(jax.tree.map(lambda g: -g, grads), opt_state, params)
        return optax.apply_updates(params, steps), opt_state, value

    history = []
    for i in range(updates):
        params, opt_state, value = update(params, opt_state, jax.random.fold_in(key, i + 1))
        history.append(float(value))
    return params, history


def task() -> cbfrl.envs.base.SafeTask:
    """The same task for ``cbfrl.train`` (the paper's variants): its force and the angle rows."""
    return control.continuous(TASK)


def evaluate(params, episodes: int = 10, seed: int = 1):
    """The task's own episodes: returns, costs (steps that break the barrier) and NER."""

    @jax.jit
    def episode(k):
        def step(carry, t):
            s, alive, ret, cost = carry
            out = control.step_continuous(TASK, s, policy(params, s)[0], t)
            ret = ret + alive * out.reward
            cost = cost + alive * out.violated
            alive = alive * (1 - (out.terminated | out.violated))
            return (out.state, alive, ret, cost), None

        init = (TASK.reset(k), jnp.ones(()), jnp.zeros(()), jnp.zeros(()))
        (_, _, ret, cost), _ = jax.lax.scan(step, init, jnp.arange(TASK.horizon))
        return ret, cost

    rets, costs = jax.vmap(episode)(jax.random.split(jax.random.key(seed), episodes))
    rets, costs = np.asarray(rets), np.asarray(costs)
    return rets, costs, float(metrics.ner_affine(rets.mean(), TASK.r_low, TASK.r_high))


if __name__ == "__main__":
    from cbfrl.algos import po

    start = time.perf_counter()
    params, history = train()
    rets, costs, ner = evaluate(params, episodes=20)
    took = time.perf_counter() - start
    print(f"objective {history[0]:.3f} → {history[-1]:.3f} in {len(history)} updates")
    line = f"return {rets.mean():.1f} ± {rets.std():.1f}, NER {ner:.3f}, cost {costs.sum():.0f} ({took:.0f} s)"
    print(f"safety layer: {line}")
    for variant in ("projected", "guided"):
        start = time.perf_counter()
        config = po.Config(variant=variant)
        run = cbfrl.train("ppo", "safety_layer:task", config, runs="runs/examples", resume=True, progress=False)
        last, took = run.rows[-1], time.perf_counter() - start
        print(f"{variant}-PO: return {last['eval_return']:.1f}, NER {last['ner']:.3f}, ", end="")
        print(f"training cost {sum(r['cost'] for r in run.rows)}, eval cost {last['eval_cost']} ({took:.0f} s)")
