"""examples/safety_layer.py: a policy with the projection inside it, trained by the gradient
through the projection (a differentiable safety layer), on a small budget."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import safety_layer


def test_the_safety_layer_trains_through_the_projection_and_never_breaks_the_band():
    # 200 updates: the objective stays near its start for about 100 and then rises within some 30
    # (seeds 0-3 alike), so that at 100 whether it has risen yet depends on the CPU's floats
    params, history = safety_layer.train(updates=200)
    assert history[-1] > 0.5 * history[0]  # (the objective is ≤ 0: it rose by more than half)
    _, costs, ner = safety_layer.evaluate(params, episodes=10)
    assert costs.sum() == 0 and ner > 0.5
    # the gradient reaches θ through the projection, finite
    starts = jax.vmap(safety_layer.TASK.reset)(jax.random.split(jax.random.key(0), 8))
    grads = jax.grad(safety_layer.objective)(params, starts, 50)
    leaves = [np.asarray(g) for g in jax.tree.leaves(grads)]
    assert all(np.isfinite(g).all() for g in leaves) and max(np.abs(g).max() for g in leaves) > 0

    # where a row binds, the layer's input is that row's solution u = (b(s) − margin)/A(s): its
    # derivative in the state is the row's (through A(s), b(s)), not the network's
    @jax.jit
    def layer_at(states):
        """Per state: the proposal, the layer's input and its active rows."""

        def one(s):
            proposal = safety_layer.HI * jnp.tanh(safety_layer.nets.mlp(params, s))
            A, b = safety_layer.control.cbf_rows(safety_layer.TASK, s, proposal[0])
            out = safety_layer.cbfrl.project(proposal, A, b - safety_layer.MARGIN, safety_layer.LO, safety_layer.HI)
            return proposal[0], out.u[0], out.active

        return jax.vmap(one)(states)

    binding = None
    for start in starts:  # (a policy may keep clear of the band from some starts)
        states = safety_layer.rollout(params, start, 300)
        proposal, u, active = (np.asarray(x) for x in layer_at(states))
        # a row that cuts the proposal (not one it meets to rounding, where the two sides'
        # derivatives differ), away from the force's bounds
        where = np.flatnonzero(
            active.any(axis=1) & (np.abs(u - proposal) > 1e-3) & (np.abs(u) < safety_layer.HI - 1e-3)
        )
        if len(where):
            binding, row = states[where[0]], int(np.argmax(active[where[0]]))
            break
    assert binding is not None, "the trained policy meets its band somewhere along 300 steps from 8 starts"

    def solution(s):
        A, b = safety_layer.control.cbf_rows(safety_layer.TASK, s, 0.0)
        return (b[row] - safety_layer.MARGIN) / A[row, 0]

    layer = jax.jacobian(lambda s: safety_layer.policy(params, s)[0])(binding)
    np.testing.assert_allclose(np.asarray(layer), np.asarray(jax.grad(solution)(binding)), rtol=1e-4, atol=1e-6)
