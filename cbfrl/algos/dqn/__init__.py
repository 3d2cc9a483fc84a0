"""DQN with barrier certificates on tasks with discrete actions: Vanilla, Projected and Ensembled
(§4.1, §5.2).

The variants differ in a few lines:

* **Vanilla**: ε-greedy over all actions; target ``y = r + γ max_a Q̄(s', a)``.
* **Projected**: behaviour and target use ``a⊥ = argmax_{a ∈ A_s(s)} Q(s, a)`` (eq 10 with a
  network); exploration draws uniformly from the safe set ``A_s``.
* **Ensembled**: ``1 + N`` networks (N = 5). Q⁰ acts (as Projected) and its target network picks
  ``a⊥`` at s' (``ensemble_select``: or the online Q⁰); the target combines the others' target
  networks at a⊥ and every member regresses on that y. The
  paper's eq (17) takes the most pessimistic, ``y = r + γ min_{i≥1} Q̄ⁱ(s', a⊥)`` (Corollary 1);
  ``ensemble_target`` offers it, the min over a random pair (REDQ, Chen et al. 2021) and the mean
  (as in Averaged-DQN, Anschel et al. 2017), the default by measurement. See :func:`td_target`.

``A_s(s)`` holds the actions that satisfy the one-step discrete-time CBF condition under the
nominal model (the task's ``violation``, for classic control
:func:`cbfrl.envs.control.action_violation`), or those a small pre-trained network classifies as
safe (``safe_set="classifier"``, the paper's accelerated variant, §5; see
:func:`fit_safe_classifier`). An empty safe set gives the least-unsafe action (flagged).

The package: :mod:`~cbfrl.algos.dqn.config` (the :class:`Config` and each variant's parts),
:mod:`~cbfrl.algos.dqn.learner` (acting, the TD targets, the loss, and the JAX-native run: one
pure function ``train(config, task, key)`` whose replay buffer, ε schedule, target syncs and
evaluations live inside ``lax.scan``, vmapped over seeds by ``train_seeds``),
:mod:`~cbfrl.algos.dqn.host_driver` (a host loop for Gymnasium envs with a spec), and here
:data:`ALGORITHM`, both drivers as ``cbfrl train`` and the run directories see them.
"""

from __future__ import annotations

from collections.abc import Callable

import jax

from cbfrl import envs
from cbfrl.algos import base
from cbfrl.algos.dqn import host_driver, learner
from cbfrl.algos.dqn.config import VARIANTS, Config, Variant
from cbfrl.envs.base import SafeTask
from cbfrl.envs.gym_task import GymTask

__all__ = ["ALGORITHM", "VARIANTS", "Config", "Variant"]

Array = jax.Array


def _init(config: Config, task: SafeTask | GymTask, key: Array):
    if isinstance(task, GymTask):
        return host_driver.init(config, task, key)
    return learner.init(config, task, key)


def _make_block(config: Config, task: SafeTask | GymTask) -> Callable:
    if isinstance(task, GymTask):
        return host_driver.make_block(config, task)  # a host loop around jitted act and update
    return base.jit_block(learner.block)(config, task)


ALGORITHM = base.Algorithm(
    name="dqn",
    summary=(
        "Train Vanilla-, Projected- or Ensembled-DQN on a classic-control task, your own task, or any "
        "Gymnasium env with discrete actions and a safety spec (--env ID_OR_MODULE:FUNCTION --spec MODULE:NAME)."
    ),
    config=Config,
    variant_help="Safety treatment: none, the projection a⊥, or the projection with the ensemble target (eq 17).",
    tasks=envs.CONTROL,
    init=_init,
    make_block=_make_block,
    block_keys=learner.block_keys,
    default_env="CartPole-v1",
    budget="total_steps",
    policy=learner.policy,
)
"""DQN with both drivers (:mod:`~cbfrl.algos.dqn.learner`'s jitted run on the JAX-native tasks,
:mod:`~cbfrl.algos.dqn.host_driver`'s loop on a :class:`~cbfrl.envs.gym_task.GymTask`) as
``cbfrl train``/``sweep`` and the run directories see it."""
