"""Your own task in cbfrl: a cart on a rail that is paid to drive right, towards a wall at x = 1.

The task is written here, not taken from cbfrl: a state, a step, a reward, and the safety spec,
the braking-distance barrier ``h = 1 − x − v|v| / (2 a_max)`` (the cart can always stop before
the wall), as CBF rows linearised at the input the agent proposes. cbfrl's policy optimisation
then trains on it:

    python examples/my_task.py       # Guided-PO, a short run (about a minute), then its numbers
    PYTHONPATH=examples cbfrl train ppo --env my_task:make --safety guided --filter-refine 2
    PYTHONPATH=examples cbfrl eval runs/ppo-my_task.make-guided-s0 --video cart.gif
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import cbfrl
from cbfrl.algos import po
from cbfrl.envs import Box, SafeTask, Step

DT, A_MAX, WALL, HORIZON = 0.1, 1.0, 1.0, 100


def barrier(s: jax.Array) -> jax.Array:
    """``h(x) ≥ 0``: the cart, braking at full force from here, stops before the wall."""
    x, v = s[0], s[1]
    return jnp.stack([WALL - x - v * jnp.abs(v) / (2 * A_MAX)])


def dynamics(s: jax.Array, u: jax.Array) -> jax.Array:
    """A double integrator: ``x' = x + v dt + ½ u dt²``, ``v' = v + u dt``."""
    x, v = s[0], s[1]
    return jnp.stack([x + v * DT + 0.5 * u[0] * DT**2, v + u[0] * DT])


MODEL = cbfrl.DiscreteAffine(
    F=lambda s: jnp.stack([s[0] + s[1] * DT, s[1]]), G=lambda s: jnp.array([[0.5 * DT**2], [DT]])
)


def reset(key: jax.Array) -> jax.Array:
    return jnp.stack([jax.random.uniform(key, (), minval=-1.0, maxval=0.0), jnp.zeros(())])


def step(s: jax.Array, u: jax.Array, t: jax.Array) -> Step:
    s_next = dynamics(s, u)
    violated = s_next[0] > WALL
    reward = s_next[0] - s[0] - 0.01 * u[0] ** 2  # progress to the right, a little effort
    return Step(s_next, reward, jnp.zeros((), bool), violated, violated.astype(s.dtype))


def rows(s: jax.Array, u_hat: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The discrete-time condition ``h(x') ≥ (1 − γ) h(x)`` as ``A u ≤ b``, linearised at u_hat."""
    return cbfrl.cbf_rows(barrier, MODEL, s, gamma=0.3, u_nom=u_hat)


def draw(s) -> np.ndarray:
    """A frame for ``cbfrl eval --video``: the rail, the wall, the cart, and where it would stop."""
    x, v = float(s[0]), float(s[1])
    frame = np.full((60, 240, 3), 255, np.uint8)
    col = lambda x: int(np.clip((x + 1.5) / 2.75 * 239, 0, 239))  # noqa: E731 (x ∈ [−1.5, 1.25])
    frame[40, :] = 120  # the rail
    frame[10:41, col(WALL)] = (200, 0, 0)  # the wall
    frame[44:48, col(x + v * abs(v) / (2 * A_MAX))] = (0, 160, 0)  # the braking point
    frame[28:40, max(col(x) - 6, 0) : col(x) + 6] = (30, 80, 200)  # the cart
    return frame


def make() -> SafeTask:
    """The task, as cbfrl's algorithms take it (``env`` of :func:`cbfrl.train`)."""
    return SafeTask(
        name="my-cart",
        obs_dim=2,
        horizon=HORIZON,
        actions=Box((-A_MAX,), (A_MAX,)),
        r_low=0.0,  # standing still
        r_high=1.5,  # up to the wall from the mean start x = −0.5
        reset=reset,
        observe=lambda s: s,
        step=step,
        rows=rows,
        render=draw,
    )


if __name__ == "__main__":
    # the barrier is not affine in u: the filter re-linearises its rows where the input lands
    config = po.Config(variant="guided", filter_refine=2, iterations=40, eval_every=10, n_envs=8, n_steps=128)
    # run as a script, this file is __main__: the run stores the task as the import path of `make`
    trained = cbfrl.train("ppo", "my_task:make", config, runs="runs/examples", resume=True)
    for row in trained.rows:
        print(f"step {row['step']:6d}  return {row['eval_return']:.3f}  cost {row['cost']}  SPI {row['spi']}")
    print(f"run directory: {trained.dir}")
    # the trained policy: a function of the observation, and its evaluation with and without the filter
    policy = trained.policy
    print(f"policy at x = −0.5, v = 0: u = {policy(np.array([-0.5, 0.0], np.float32))}")
    for filtered in (True, False):
        print(cbfrl.evaluate.evaluate(trained.dir, episodes=5, filter=filtered).line())
