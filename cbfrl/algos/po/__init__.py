"""Policy optimization (§4.2, §5.3): Penalized-PO, Projected-PO and Guided-PO, optionally behind
the CBF filter, and the baselines PPO-Lagrangian, CPO and PCPO. The package:

* :mod:`~cbfrl.algos.po.config`: the :class:`Config` and each variant's parts (``VARIANTS``);
* :mod:`~cbfrl.algos.po.networks`: the policy, value and compensator networks, acting and the filter;
* :mod:`~cbfrl.algos.po.losses`: the rollout, GAE, the learning reward and PPO's loss;
* :mod:`~cbfrl.algos.po.steps`: one policy step per variant (``POLICY_STEPS``);
* :mod:`~cbfrl.algos.po.updates`: the update (PPO's epochs, then the variant's step) and its record;
* :mod:`~cbfrl.algos.po.jax_driver` (the JAX-native tasks: one jitted ``train(config, task, key)``)
  and :mod:`~cbfrl.algos.po.host_driver` (Gymnasium's MuJoCo tasks and specs: a host loop); both
  hand the same rollout to the same jitted update;
* here, :data:`ALGORITHM`: both drivers as ``cbfrl train`` and the run directories see them.

The variants:

* **Penalized-PO**: PPO with the adaptive KL penalty (Schulman et al. 2017, §4)
  on the learning reward ``r − λ·c``, c = 1 on a violation. Each iteration collects
  ``n_steps × n_envs`` transitions with the Gaussian policy, estimates advantages by GAE(γ, λ_GAE),
  and takes ``epochs × minibatches`` Adam steps on
  ``−E[ρ Â] + β E[KL(π_old ‖ π)] + c_v E[(V − R̂)²] − c_H E[H(π)]``, ρ = π/π_old; β doubles when the
  iteration's KL exceeds 1.5 × kl_target and halves below kl_target / 1.5.
* **Projected-PO**: the policy moves by the two-step update of eq (7)-(8) in closed form (36)
  (:func:`cbfrl.algos.po.steps.projected_policy_step`, :func:`cbfrl.safety.projected_step`): the natural-gradient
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

import functools
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from cbfrl import envs
from cbfrl.algos import base
from cbfrl.algos.po import host_driver, jax_driver
from cbfrl.algos.po.config import VARIANTS, Config, Variant
from cbfrl.algos.po.updates import block_keys
from cbfrl.envs.base import HostTask, SafeTask
from cbfrl.policies import Policy, host_net

__all__ = ["ALGORITHM", "VARIANTS", "Config", "Variant", "policy"]

Array = jax.Array


def _kind(task: Any) -> None:
    if not isinstance(task, SafeTask | HostTask):
        raise TypeError(f"ppo trains on a SafeTask with a Box input or on a HostTask, got {type(task).__name__}")


def _init(config: Config, task: SafeTask | HostTask, key: Array):
    _kind(task)
    return jax_driver.init(config, task, key) if isinstance(task, SafeTask) else host_driver.init(config, task, key)


def _make_block(config: Config, task: SafeTask | HostTask) -> Callable:
    _kind(task)
    if isinstance(task, SafeTask):
        if config.env_processes:
            raise ValueError(f"env_processes is for a Gymnasium env with a spec; task {task.name!r} steps in JAX")
        return base.jit_block(jax_driver.block)(config, task)
    return host_driver.make_block(config, task)  # a host loop over the engine's envs around jitted act and update


@functools.cache
def _host_bounds(spec: HostTask) -> tuple[np.ndarray, np.ndarray]:
    envs = spec.make(1)
    return envs.lo, envs.hi


def policy(config: Config, task: SafeTask | HostTask, carry) -> Policy:
    """The deterministic policy of either driver's carry: the mean input μθ plus Guided-PO's φ
    (eq 32) on the normalised observation, clipped to the input box; the run deploys the filter
    when ``config.filtered``."""
    learner, f32 = carry.learner, np.float32
    lo, hi = _host_bounds(task) if isinstance(task, HostTask) else (np.asarray(task.lo), np.asarray(task.hi))
    n = learner.normalizer
    scale = np.sqrt(np.asarray(n.var, f32) + f32(1e-8))  # networks.normalize
    guide = host_net(learner.guide) if config.parts.guide else None
    info = {"filter": config.filtered, "margin": config.shield_margin, "refine": config.filter_refine}
    net = host_net(learner.params.policy)
    shift, low, high = np.asarray(n.mean, f32), lo.astype(f32), hi.astype(f32)
    return Policy("mean", net, shift, scale, clip=10.0, guide=guide, low=low, high=high, info=info)


ALGORITHM = base.Algorithm(
    name="ppo",
    summary=(
        "Train Penalized-, Projected- or Guided-PO on a classic-control task's continuous input, the "
        "intersection, a MuJoCo locomotion task with its velocity limit, or your own task (--env "
        "module:function), optionally behind the per-step CBF filter (--shield)."
    ),
    config=Config,
    variant_help=(
        "Safety treatment: the reward penalty, the policy-parameter projection of eq (7)-(8), (36), "
        "that projection with the guided deployment of eq (32), or a standard baseline on the expected "
        "cost (PPO-Lagrangian, CPO, PCPO; --cost-limit per step)."
    ),
    tasks={**envs.CONTINUOUS, **envs.LOCOMOTION},
    init=_init,
    make_block=_make_block,
    block_keys=block_keys,
    default_env="CartPole-v1",
    tag=lambda config: "-shield" if config.shield else "",
    budget="iterations",
    policy=policy,
)
"""Policy optimization with both drivers (:mod:`~cbfrl.algos.po.host_driver` for MuJoCo and
Gymnasium specs, :mod:`~cbfrl.algos.po.jax_driver` for the JAX-native tasks) as ``cbfrl
train``/``sweep`` and the run directories see it."""
