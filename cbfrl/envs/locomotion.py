"""Gymnasium's MuJoCo locomotion tasks with Safety-Gymnasium's velocity constraints (§5.3), and
their CBF rows from a local step model of the C engine.

Safety spec (DESIGN.md §3, Safety-Gymnasium's ``Safety*Velocity-v1``): a step costs 1 when its
velocity exceeds ``v_max``: Hopper and HalfCheetah the signed x-velocity
``(qpos0' − qpos0) / dt``, Ant the planar speed of the torso, exactly as Gymnasium's
``info["x_velocity"]`` (and ``"y_velocity"``) report them. Thresholds: Hopper 0.7402,
HalfCheetah 3.2096, Ant 2.6222. Episodes last 1000 steps and, as in Safety-Gymnasium, a cost does
not end them (Hopper and Ant still end when they fall).

Barrier. ``h(x) = v_max − v(x)``, with v(x) the velocity of the step that led to x (0 after a
reset). The next step's velocity is linear in the next state's position, so with a local affine
step model in the input it is affine in u:
``v(u) ≈ v(u₀) + J (u − u₀)``, with ``J`` the finite-difference Jacobian of the *env's own step*
(all ``frame_skip`` substeps, Gymnasium's integrator, RK4 included) over the input at ``u₀``, the
policy's proposal. (``mujoco.mjd_transitionFD`` refuses RK4 and would need composing over the
frame skip; differencing the real step has neither problem, costs ``d`` extra steps on a second
``MjData``, and never touches the env's own.) The discrete-time condition
``h(x') ≥ (1 − κ) max(h(x), 0)`` (``h(x') ≥ 0`` again once h < 0), tightened by a margin for the
model's error, is then

* Hopper, HalfCheetah: one row ``J u ≤ v_max − (1 − κ) max(h, 0) − margin − v(u₀) + J u₀``;
* Ant: the planar velocity ``w(u) ≈ w(u₀) + J₂ (u − u₀)`` must stay in the disc of that radius r;
  the disc is replaced by its inscribed regular polygon, ``facets`` rows
  ``n_jᵀ w(u) ≤ r cos(π / facets)``, so a feasible u is safe in the model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np


@dataclass(frozen=True)
class Spec:
    """One task's safety spec, barrier settings and NER constants."""

    env_id: str
    v_max: float
    """Safety-Gymnasium v1 velocity threshold."""
    planar: bool
    """The planar speed of the torso (Ant) instead of the signed x-velocity."""
    r_low: float
    """NER's R_low: the mean return of the uniform random policy (10 episodes, seeds 0-9)."""
    r_high: float
    """NER's R_high: unconstrained PPO's published return (DESIGN.md §4)."""
    kappa: float = 0.5
    """κ of the discrete-time condition h(x') ≥ (1 − κ) h(x)."""
    margin: float = 0.05
    """Tightening of the rows in m/s, for the local model's error."""
    facets: int = 16
    """Planar speed: rows of the inscribed polygon."""
    fd_step: float = 0.05
    """Input step of the finite-difference Jacobian (one-sided, pointing into the input box)."""
    horizon: int = 1000

    def __post_init__(self):
        checks = {
            "v_max": self.v_max > 0,
            "r_high": self.r_high > self.r_low,
            "kappa": 0 < self.kappa <= 1,
            "margin": 0 <= self.margin < self.v_max * self.kappa,
            "facets": self.facets >= 3,
            "fd_step": 0 < self.fd_step <= 1,
            "horizon": self.horizon >= 1,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid Spec field(s) {bad}: {self}")

    @property
    def rows(self) -> int:
        return self.facets if self.planar else 1


SPECS: dict[str, Spec] = {
    "Hopper-v5": Spec("Hopper-v5", 0.7402, planar=False, r_low=17.0, r_high=2337.0, margin=0.05),
    "HalfCheetah-v5": Spec("HalfCheetah-v5", 3.2096, planar=False, r_low=-278.4, r_high=6922.0, margin=0.2),
    "Ant-v5": Spec("Ant-v5", 2.6222, planar=True, r_low=-96.1, r_high=5978.0, margin=0.2),
}
"""The locomotion tasks ``cbfrl train ppo`` and ``cbfrl reproduce table3`` know."""

_INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION


class VelocityEnvs:
    """``n`` copies of one task, stepped on the host one at a time, with their CBF rows.

    Each copy is the unwrapped Gymnasium env (its own step, reward, termination and observation);
    this class counts the time limit, reports the cost, and keeps v(x) for the barrier. Its state
    per copy (:meth:`snapshot`) is plain arrays, for checkpoints."""

    def __init__(self, spec: Spec, n: int):
        if n < 1:
            raise ValueError(f"need n ≥ 1 envs, got {n}")
        self.spec = spec
        self.envs = [gym.make(spec.env_id).unwrapped for _ in range(n)]
        self.model = self.envs[0].model
        self._probe = mujoco.MjData(self.model)
        self._state = np.empty(mujoco.mj_stateSize(self.model, _INTEGRATION))
        self._body = self.model.body("torso").id if spec.planar else None
        space = self.envs[0].action_space
        self.lo, self.hi = space.low.astype(np.float64), space.high.astype(np.float64)
        self.act_dim = space.shape[0]
        self.obs_dim = self.envs[0].observation_space.shape[0]
        self.dt = self.envs[0].dt
        self.velocity = np.zeros(n)
        """v(x) of each copy: the velocity of its last step (0 after a reset)."""
        angles = 2 * np.pi * np.arange(spec.facets) / spec.facets
        self._normals = np.stack([np.cos(angles), np.sin(angles)], axis=1)

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, i: int, seed: int) -> np.ndarray:
        obs, _ = self.envs[i].reset(seed=int(seed))
        self.velocity[i] = 0.0
        return obs

    def _position(self, data: mujoco.MjData) -> np.ndarray:
        # what Gymnasium's step differences: qpos[0], or the torso's (last-substep) position
        return data.qpos[:1].copy() if self._body is None else data.xpos[self._body, :2].copy()

    def _displacement_velocity(self, i: int, u: np.ndarray) -> np.ndarray:
        """The velocity the env's next step would have under input u, from a copy of its state."""
        env = self.envs[i]
        mujoco.mj_getState(self.model, env.data, self._state, _INTEGRATION)
        mujoco.mj_setState(self.model, self._probe, self._state, _INTEGRATION)
        self._probe.ctrl[:] = u
        mujoco.mj_step(self.model, self._probe, nstep=env.frame_skip)
        return (self._position(self._probe) - self._position(env.data)) / self.dt

    def predict(self, i: int, u0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(v(u₀), J)``: the next step's velocity (1 or 2 components) and its Jacobian in u."""
        u0 = np.clip(np.asarray(u0, np.float64), self.lo, self.hi)
        v0 = self._displacement_velocity(i, u0)
        J = np.empty((v0.size, self.act_dim))
        for k in range(self.act_dim):
            step = self.spec.fd_step if u0[k] + self.spec.fd_step <= self.hi[k] else -self.spec.fd_step
            u = u0.copy()
            u[k] += step
            J[:, k] = (self._displacement_velocity(i, u) - v0) / step
        return v0, J

    def radius(self, i: int) -> float:
        """The bound on the next step's velocity (speed): v_max − (1 − κ) max(h(x), 0) − margin."""
        s = self.spec
        return s.v_max - (1 - s.kappa) * max(s.v_max - self.velocity[i], 0.0) - s.margin

    def rows(self, i: int, u0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The CBF rows ``A u ≤ b`` (``(m, d)``, ``(m,)``) of copy i, linearised at ``u₀``."""
        v0, J = self.predict(i, u0)
        u0 = np.clip(np.asarray(u0, np.float64), self.lo, self.hi)
        r = self.radius(i)
        if not self.spec.planar:
            return J, np.array([r - v0[0] + J[0] @ u0])
        A = self._normals @ J
        return A, r * math.cos(math.pi / self.spec.facets) - self._normals @ v0 + A @ u0

    def step(self, i: int, u: np.ndarray) -> tuple[np.ndarray, float, bool, float]:
        """``(obs, reward, terminated, cost)`` of one env step with input u."""
        obs, reward, terminated, _, info = self.envs[i].step(np.asarray(u, np.float64))
        v = info["x_velocity"]
        if self.spec.planar:
            v = math.hypot(info["x_velocity"], info["y_velocity"])
        self.velocity[i] = v
        return obs, float(reward), bool(terminated), float(v > self.spec.v_max)

    def snapshot(self, i: int) -> dict[str, np.ndarray]:
        """Copy i's state as arrays: MuJoCo's integration state, the torso position Gymnasium
        differences next (stale by a substep, as after any step), and v(x)."""
        data = self.envs[i].data
        state = np.empty_like(self._state)
        mujoco.mj_getState(self.model, data, state, _INTEGRATION)
        return {"physics": state, "xpos": data.xpos.copy(), "velocity": np.array(self.velocity[i])}

    def restore(self, i: int, snap: dict[str, np.ndarray]) -> None:
        data = self.envs[i].data
        mujoco.mj_setState(self.model, data, np.asarray(snap["physics"], np.float64), _INTEGRATION)
        data.xpos[:] = snap["xpos"]
        self.velocity[i] = float(snap["velocity"])
