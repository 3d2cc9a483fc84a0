"""DQN's config, and each variant's parts (:data:`VARIANTS`); the TD target of each variant is
:data:`cbfrl.algos.dqn.learner.TD_TARGETS`'s."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

from cbfrl.algos import base
from cbfrl.checks import check_literals


class Variant(NamedTuple):
    """What a DQN variant is made of."""

    safe: bool = False
    """Behaviour and target keep to the safe set A_s (the projection a⊥)."""
    ensemble: bool = False
    """N more networks, whose target members give the TD target at a⊥ (eq 17)."""


VARIANTS: dict[str, Variant] = {
    "vanilla": Variant(),
    "projected": Variant(safe=True),
    "ensembled": Variant(safe=True, ensemble=True),
}
"""Each variant's parts."""


@dataclass(frozen=True)
class Config:
    """DQN on a :class:`~cbfrl.envs.base.SafeTask` with discrete actions. Defaults: CleanRL's CartPole settings (step
    size, batch, buffer, target interval, ε schedule) with a 64-64 network, an update every 4 steps
    and learning from step 1,000, for budgets of about 50k steps."""

    variant: Literal["vanilla", "projected", "ensembled"] = "projected"
    """Safety treatment: none, the projection a⊥, or the projection with the ensemble target (17)."""
    ensemble: int = 5
    """N, the networks in the target of eq (17) beside the acting Q⁰ (ensembled only)."""
    ensemble_target: Literal["min", "pair", "mean"] = "mean"
    """How the N target values at a⊥ combine (ensembled only): their mean, their min (the paper's
    eq 17), or the min of a pair drawn anew for every update (REDQ's in-target minimisation).
    The mean is the only one of the three that learned on all of Table 2's tasks (the min and the
    pair learned nothing on Acrobot; docs/measurements.md)."""
    ensemble_select: Literal["target", "online"] = "target"
    """Which Q⁰ picks a⊥ at s' for the ensemble's target (ensembled only): its target network Q̄⁰,
    as Projected-DQN's target picks it (eq 17 with every Q_t read as its target network), or the
    online Q⁰ (Double DQN's decoupling of the choice from the values). The target network learned
    more on MountainCar at no cost elsewhere (docs/reproduction.md's Table 2 section)."""
    total_steps: int = 50_000
    """Environment steps of training."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of each Q-network."""
    lr: float = 2.5e-4
    """Adam step size."""
    gamma: float = 0.99
    """Discount factor."""
    batch_size: int = 128
    """Transitions per gradient step."""
    buffer_size: int = 10_000
    """Replay buffer capacity (transitions)."""
    learning_starts: int = 1_000
    """Environment steps before the first gradient step."""
    train_freq: int = 4
    """Environment steps between training phases."""
    gradient_steps: int = 1
    """Gradient steps per training phase (each on a fresh minibatch)."""
    target_update: int = 500
    """Environment steps between copies of the online networks into the targets."""
    eps_start: float = 1.0
    """ε, the probability of an exploratory action, at the first step."""
    eps_end: float = 0.05
    """ε after the exploration fraction of training, and to the end."""
    exploration_fraction: float = 0.5
    """ε falls linearly from eps_start to eps_end over this fraction of total_steps."""
    explore_repeat: int = 1
    """Longest run of one exploratory action (εz-greedy; 1 is plain ε-greedy, see :func:`act`)."""
    obs_box: tuple[float, ...] = ()
    """``(low₁ … low_n, high₁ … high_n)``: the networks see the observation mapped affinely from
    this box to ``[−1, 1]`` (empty: as the task gives it). For inputs of very different ranges,
    such as MountainCar's position (±0.9 about its centre) and velocity (±0.07)."""
    max_grad_norm: float = 10.0
    """Gradient clipping (global norm per network)."""
    eval_every: int = 5_000
    """Environment steps between greedy evaluations (a multiple of train_freq)."""
    eval_episodes: int = 10
    """Episodes per evaluation."""
    safe_set: Literal["model", "classifier"] = "model"
    """How A_s(s) is decided: the nominal model's CBF condition, or the pre-trained classifier."""
    classifier_threshold: float = 0.9
    """Classifier: an action counts as safe when its predicted probability is at least this."""

    def __post_init__(self):
        every = self.eval_every >= self.train_freq and self.eval_every % self.train_freq == 0
        rules = {
            "ensemble": (self.ensemble >= 1, "≥ 1"),
            "total_steps": (self.total_steps >= self.eval_every, f"≥ eval_every = {self.eval_every}"),
            "hidden": (len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden), "one or more widths ≥ 1"),
            "lr": (self.lr > 0, "> 0"),
            "gamma": (0 <= self.gamma < 1, "in [0, 1)"),
            "batch_size": (self.batch_size >= 1, "≥ 1"),
            "buffer_size": (self.buffer_size >= self.batch_size, f"≥ batch_size = {self.batch_size}"),
            "learning_starts": (self.learning_starts >= 0, "≥ 0"),
            "train_freq": (self.train_freq >= 1, "≥ 1"),
            "gradient_steps": (self.gradient_steps >= 1, "≥ 1"),
            "target_update": (self.target_update >= 1, "≥ 1"),
            "eps_start": (0 <= self.eps_start <= 1, "in [0, 1]"),
            "eps_end": (0 <= self.eps_end <= 1, "in [0, 1]"),
            "exploration_fraction": (0 < self.exploration_fraction <= 1, "in (0, 1]"),
            "explore_repeat": (self.explore_repeat >= 1, "≥ 1"),
            "max_grad_norm": (self.max_grad_norm > 0, "> 0"),
            "eval_every": (every, f"a positive multiple of train_freq = {self.train_freq}"),
            "eval_episodes": (self.eval_episodes >= 1, "≥ 1"),
            "classifier_threshold": (0 < self.classifier_threshold < 1, "in (0, 1)"),
        }
        if self.obs_box:
            n = len(self.obs_box) // 2
            low, high = self.obs_box[:n], self.obs_box[n:]
            ok = len(self.obs_box) % 2 == 0 and all(h > lo for lo, h in zip(low, high, strict=True))
            rules["obs_box"] = (ok, "the lows then the highs, each high > its low")
        base.check_config(self, rules)
        check_literals(self)
        if self.paired and self.ensemble < 2:
            raise ValueError(f"ensemble_target='pair' needs ensemble ≥ 2, got {self.ensemble}")

    @property
    def parts(self) -> Variant:
        """The variant's parts (:data:`VARIANTS`)."""
        return VARIANTS[self.variant]

    @property
    def n_q(self) -> int:
        """Networks trained: Q⁰ plus the N of the ensemble target."""
        return 1 + self.ensemble if self.parts.ensemble else 1

    @property
    def paired(self) -> bool:
        """The target is the min over a random pair of members (``ensemble_target="pair"``)."""
        return self.parts.ensemble and self.ensemble_target == "pair"

    @property
    def n_evals(self) -> int:
        return self.total_steps // self.eval_every

    @property
    def safe(self) -> bool:
        """Behaviour and target keep to the safe set A_s (every variant but Vanilla)."""
        return self.parts.safe
