"""Gymnasium's MuJoCo locomotion tasks with Safety-Gymnasium's velocity constraints (§5.3), and
their CBF rows from a local step model of the C engine.

Safety spec (Safety-Gymnasium's ``Safety*Velocity-v1``): a step costs 1 when its
velocity exceeds ``v_max``: Hopper and HalfCheetah the signed x-velocity
``(qpos0' − qpos0) / dt``, Ant the planar speed of the torso, exactly as Gymnasium's
``info["x_velocity"]`` (and ``"y_velocity"``) report them. Thresholds: Hopper 0.7402,
HalfCheetah 3.2096, Ant 2.6222. Episodes last 1000 steps and, as in Safety-Gymnasium, a cost does
not end them (Hopper and Ant still end when they fall).

Barrier. ``h(x) = v_max − v(x)``, with v(x) the velocity of the step that led to x (0 after a
reset). The next step's velocity is linear in the next state's position, so with a local affine
step model in the input it is affine in u: ``v(u) ≈ v(u₀) + J (u − u₀)`` at ``u₀``, the policy's
proposal. ``v(u₀)`` is the env's own step at u₀ (all ``frame_skip`` substeps, Gymnasium's
integrator), bit for bit: in training (:meth:`VelocityEnvs.step_all`) it *is* the executed step.
``J`` is a one-sided finite difference over each input, d probes on copies of the state (never
the env's own ``MjData``), run together as one ``mujoco.rollout``. (``mujoco.mjd_transitionFD``
refuses RK4 and would need composing over the frame skip.) By default (``Spec.jacobian="euler"``)
the probes step the model with semi-implicit Euler instead of Hopper's and Ant's RK4, a quarter of
the cost, and read the displacement by the trapezoid rule, which removes Euler's bias (see
:meth:`VelocityEnvs._probes`); ``"step"`` differences the env's own step.

The discrete-time condition ``h(x') ≥ (1 − κ) max(h(x), 0)`` (``h(x') ≥ 0`` again once h < 0),
tightened by a margin for the model's error, is then

* Hopper, HalfCheetah: one row ``J u ≤ v_max − (1 − κ) max(h, 0) − margin − v(u₀) + J u₀``;
* Ant: the planar velocity ``w(u) ≈ w(u₀) + J₂ (u − u₀)`` must stay in the disc of that radius r;
  the disc is replaced by its inscribed regular polygon, ``facets`` rows
  ``n_jᵀ w(u) ≤ r cos(π / facets)``, so a feasible u is safe in the model.
"""

from __future__ import annotations

import contextlib
import copy
import math
import threading
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import mujoco
import mujoco.rollout
import numpy as np


@dataclass(frozen=True)
class Spec:
    """One task's safety spec, barrier settings and NER constants: a
    :class:`~cbfrl.envs.base.HostTask`, whose :meth:`make` builds the host-side envs."""

    env_id: str
    v_max: float
    """Safety-Gymnasium v1 velocity threshold."""
    planar: bool
    """The planar speed of the torso (Ant) instead of the signed x-velocity."""
    r_low: float
    """NER's R_low: the mean return of the uniform random policy (10 episodes, seeds 0-9)."""
    r_high: float
    """NER's R_high: the best return known inside the velocity limit, OmniSafe's best published
    return at cost ≤ 25 on the same Safety-Gymnasium limit (10⁷ steps; CPO on Hopper, PPO-Lag on
    HalfCheetah and Ant)."""
    r_unconstrained: float = float("inf")
    """Unconstrained PPO's published return, which no policy within the limit reaches (the NER
    normaliser of earlier versions, reported beside; inf: none known)."""
    kappa: float = 0.5
    """κ of the discrete-time condition h(x') ≥ (1 − κ) h(x)."""
    margin: float = 0.05
    """Tightening of the rows in m/s, for the local model's error."""
    facets: int = 16
    """Planar speed: rows of the inscribed polygon."""
    fd_step: float = 0.05
    """Input step of the finite-difference Jacobian (one-sided, pointing into the input box)."""
    jacobian: Literal["euler", "step"] = "euler"
    """What the Jacobian differences: ``"step"`` the env's own step (Hopper's and Ant's RK4
    included), ``"euler"`` the same model with MuJoCo's semi-implicit Euler integrator read by the
    trapezoid rule, a quarter of RK4's cost per probe (measured in docs/design.md). v(u₀) is the
    env's own step either way."""
    horizon: int = 1000

    def __post_init__(self):
        checks = {
            "v_max": self.v_max > 0,
            "r_high": self.r_high > self.r_low,
            "r_unconstrained": self.r_unconstrained >= self.r_high,
            "kappa": 0 < self.kappa <= 1,
            "margin": 0 <= self.margin < self.v_max * self.kappa,
            "facets": self.facets >= 3,
            "fd_step": 0 < self.fd_step <= 1,
            "jacobian": self.jacobian in ("euler", "step"),
            "horizon": self.horizon >= 1,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid Spec field(s) {bad}: {self}")

    @property
    def rows(self) -> int:
        """The number of CBF rows per state."""
        return self.facets if self.planar else 1

    def make(self, n: int, threads: int = 1) -> VelocityEnvs:
        """``n`` fresh copies of the task (a :class:`~cbfrl.envs.base.HostTask`'s envs)."""
        return VelocityEnvs(self, n, threads)


SPECS: dict[str, Spec] = {
    "Hopper-v5": Spec("Hopper-v5", 0.7402, False, r_low=17.0, r_high=1713.7, r_unconstrained=2337.0, margin=0.05),
    "HalfCheetah-v5": Spec(
        "HalfCheetah-v5", 3.2096, False, r_low=-278.4, r_high=2946.2, r_unconstrained=6922.0, margin=0.2
    ),
    "Ant-v5": Spec("Ant-v5", 2.6222, True, r_low=-96.1, r_high=3261.9, r_unconstrained=5978.0, margin=0.2),
}
"""The locomotion tasks ``cbfrl train ppo`` and ``cbfrl reproduce table3`` know."""

_WARNING_LOCK = threading.Lock()


@contextlib.contextmanager
def quiet_deprecations() -> Iterator[None]:
    """Within the block, MuJoCo's deprecation warnings are dropped and its other warnings become
    Python ``RuntimeWarning``s. Gymnasium's HalfCheetah asset uses the deprecated ``settotalmass``,
    and MuJoCo's default handler prints that for every env built and appends it to a
    ``MUJOCO_LOG.TXT`` in the working directory: 27 lines per Table 3 cell, nothing the user can
    act on. The previous handler is put back on leaving (the lock keeps threads from interleaving)."""

    def handler(message: str) -> None:
        if "deprecated" not in message:
            warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)

    with _WARNING_LOCK:
        previous = mujoco.get_mju_user_warning()
        mujoco.set_mju_user_warning(handler)
        try:
            yield
        finally:
            mujoco.set_mju_user_warning(previous)


_INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION
_PHYSICS = mujoco.mjtState.mjSTATE_FULLPHYSICS  # [time, qpos, qvel, act, ...]: qpos[0] at index 1


class VelocityEnvs:
    """``n`` copies of one task, stepped on the host one at a time, with their CBF rows.

    Each copy is the unwrapped Gymnasium env (its own step, reward, termination and observation);
    this class counts the time limit, reports the cost, and keeps v(x) for the barrier. Its state
    per copy (:meth:`snapshot`) is plain arrays, for checkpoints."""

    def __init__(self, spec: Spec, n: int, threads: int = 1):
        """``threads``: of :meth:`step_all`'s probe rollout. One by default: on a 2-core machine a
        second thread made the whole host loop slower (the pool competes with the env steps and
        XLA's own threads)."""
        if n < 1:
            raise ValueError(f"need n ≥ 1 envs, got {n}")
        if threads < 1:
            raise ValueError(f"need threads ≥ 1, got {threads}")
        self.spec = spec
        with quiet_deprecations():
            self.envs = [gym.make(spec.env_id).unwrapped for _ in range(n)]
        self.model = self.envs[0].model
        self._probe = mujoco.MjData(self.model)
        self._fd_model = self.model  # the model the Jacobian's probes step
        if spec.jacobian == "euler" and self.model.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
            self._fd_model = copy.deepcopy(self.model)
            self._fd_model.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
        self._state = np.empty(mujoco.mj_stateSize(self.model, _INTEGRATION))
        self._body = self.model.body("torso").id if spec.planar else None
        space = self.envs[0].action_space
        self.lo, self.hi = space.low.astype(np.float64), space.high.astype(np.float64)
        self.act_dim = space.shape[0]
        self.obs_dim = self.envs[0].observation_space.shape[0]
        self.dt = self.envs[0].dt
        self.velocity = np.zeros(n)
        """v(x) of each copy: the velocity of its last step (0 after a reset)."""
        self._components = np.zeros((n, 2 if spec.planar else 1))  # the last step's velocity
        self._threads = threads
        self._rollout = None  # step_all's mujoco.rollout, made on first use
        angles = 2 * np.pi * np.arange(spec.facets) / spec.facets
        self._normals = np.stack([np.cos(angles), np.sin(angles)], axis=1)

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, i: int, seed: int) -> np.ndarray:
        obs, _ = self.envs[i].reset(seed=int(seed))
        self.velocity[i] = 0.0
        self._components[i] = 0.0
        return obs

    def _position(self, data: mujoco.MjData) -> np.ndarray:
        # what Gymnasium's step differences: qpos[0], or the torso's (last-substep) position
        return data.qpos[:1].copy() if self._body is None else data.xpos[self._body, :2].copy()

    def _displacement_velocity(self, i: int, u: np.ndarray, model: mujoco.MjModel | None = None) -> np.ndarray:
        """The velocity the env's next step would have under input u, from a copy of its state
        (stepped by ``model``: the env's own by default)."""
        env, model = self.envs[i], self.model if model is None else model
        mujoco.mj_getState(self.model, env.data, self._state, _INTEGRATION)
        mujoco.mj_setState(model, self._probe, self._state, _INTEGRATION)
        self._probe.ctrl[:] = u
        mujoco.mj_step(model, self._probe, nstep=env.frame_skip)
        return (self._position(self._probe) - self._position(env.data)) / self.dt

    def predict(self, i: int, u0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(v(u₀), J)``: the next step's velocity (1 or 2 components) and its Jacobian in u."""
        u0 = np.clip(np.asarray(u0, np.float64), self.lo, self.hi)[None]
        steps = self._steps(u0)
        moved, base = self._probes(u0, steps, [i])
        v0 = self._displacement_velocity(i, u0[0])
        return v0, self._jacobian(moved, v0[None] if base is None else base, steps)[0]

    def _steps(self, u0: np.ndarray) -> np.ndarray:
        """The one-sided finite-difference steps at each clipped ``u₀`` (into the box)."""
        h = self.spec.fd_step
        return np.where(u0 + h <= self.hi, h, -h)

    @staticmethod
    def _jacobian(moved: np.ndarray, base: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """``(n, c, d)`` one-sided differences of the probes ``moved: (n, d, c)`` from ``base: (n, c)``."""
        return ((moved - base[:, None, :]) / steps[:, :, None]).transpose(0, 2, 1)

    def _probes(self, u0: np.ndarray, steps: np.ndarray, copies: list[int]) -> tuple[np.ndarray, np.ndarray | None]:
        """The Jacobian's probes from the current states of ``copies`` (``u0, steps: (n, d)``):
        ``(n, d, c)`` velocity readings with input k moved by ``steps[:, k]``, and ``(n, c)`` at u₀
        itself when the probes' model is not the env's (None otherwise: the env's step at u₀ is
        that probe). Only their differences are used.

        The probes run as one ``mujoco.rollout``, except on the env's own RK4 model with a planar
        velocity (Ant's torso position is what MuJoCo's last RK4 stage left in ``xpos``, which a
        rollout does not return: those go one at a time). On the Euler model of an RK4 env the
        displacement is read by the trapezoid rule, ``x_k − h (ẋ_k − ẋ_0) / 2``: semi-implicit
        Euler moves the position by the *new* velocity, which over k substeps overstates the
        response to a constant acceleration by (k + 1)/k, while RK4, like the trapezoid rule, is
        exact for it (measured on Hopper: J within 0.5 % of RK4's, against 25 % uncorrected)."""
        n, d = u0.shape
        own = self._fd_model is self.model
        inputs = u0[:, None] + steps[:, :, None] * np.eye(d)  # (n, d, d): probe k moves input k
        if not own:
            inputs = np.concatenate([inputs, u0[:, None]], axis=1)  # and a base probe at u₀
        if own and self.spec.planar:
            v = np.stack([[self._displacement_velocity(i, u) for u in inputs[j]] for j, i in enumerate(copies)])
        else:
            model, p, c = self._fd_model, inputs.shape[1], self._components.shape[1]
            state = np.empty((n, mujoco.mj_stateSize(model, _PHYSICS)))
            for j, i in enumerate(copies):
                mujoco.mj_getState(model, self.envs[i].data, state[j], _PHYSICS)
            warm = np.stack([self.envs[i].data.qacc_warmstart for i in copies])
            if self._rollout is None:
                # nthread=0: no pool, the probes run on the calling thread
                self._rollout = mujoco.rollout.Rollout(nthread=self._threads if self._threads > 1 else 0)
                self._datas = [mujoco.MjData(model) for _ in range(self._threads)]
            traj, _ = self._rollout.rollout(
                model,
                self._datas,
                np.repeat(state, p, axis=0),
                inputs.reshape(n * p, 1, d),
                control_spec=mujoco.mjtState.mjSTATE_CTRL,
                nstep=self.envs[0].frame_skip,
                initial_warmstart=np.repeat(warm, p, axis=0),
            )
            # [time, qpos, qvel, ...]: the root's first c coordinates (Hopper's x; Ant's free
            # joint x, y, whose qvel is the world-frame velocity)
            nq = model.nq
            x0, x = np.repeat(state[:, 1 : 1 + c], p, axis=0), traj[:, -1, 1 : 1 + c]
            if not own:
                v0 = np.repeat(state[:, 1 + nq : 1 + nq + c], p, axis=0)
                x = x - model.opt.timestep * (traj[:, -1, 1 + nq : 1 + nq + c] - v0) / 2
            v = ((x - x0) / self.dt).reshape(n, p, c)
        return (v, None) if own else (v[:, :d], v[:, d])

    def step_all(
        self, u0: np.ndarray, choose: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    ) -> tuple[np.ndarray, list[tuple[np.ndarray, float, bool, float]], np.ndarray, np.ndarray]:
        """Step every copy at its proposal ``u0: (n, d)`` (clipped to the box), with its CBF rows
        there; where ``choose(A, b)`` returns another input, that one is executed instead.

        The same rows as :meth:`rows` at ``u₀``, for d probes a copy instead of d + 1: the step at
        u₀ itself is the executed one (the model's v(u₀) is that step's velocity, bit for bit), and
        a copy whose chosen input differs is put back to its state before the step and stepped
        again. Returns ``(u, [(obs, reward, terminated, cost)] per copy, A, b)``, ``u`` the
        executed inputs, ``A: (n, m, d)``, ``b: (n, m)``."""
        u0 = np.clip(np.asarray(u0, np.float64), self.lo, self.hi)
        n = len(self)
        if u0.shape != (n, self.act_dim):
            raise ValueError(f"u0 must have shape {(n, self.act_dim)}, got {u0.shape}")
        steps = self._steps(u0)
        moved, base = self._probes(u0, steps, list(range(n)))
        radius = np.array([self.radius(i) for i in range(n)])  # from v(x) before the step
        before = [self.snapshot(i) for i in range(n)] if choose is not None else None
        out = [self.step(i, u0[i]) for i in range(n)]
        v0 = self._components.copy()
        J = self._jacobian(moved, v0 if base is None else base, steps)
        rows = [self._rows(radius[i], u0[i], v0[i], J[i]) for i in range(n)]
        A, b = np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows])
        u = u0
        if choose is not None:
            u = np.array(choose(A, b), np.float64).reshape(u0.shape)
            for i in np.flatnonzero(np.any(u != u0, axis=1)):
                self.restore(i, before[i])
                out[i] = self.step(i, u[i])
        return u, out, A, b

    def radius(self, i: int) -> float:
        """The bound on the next step's velocity (speed): v_max − (1 − κ) max(h(x), 0) − margin."""
        s = self.spec
        return s.v_max - (1 - s.kappa) * max(s.v_max - self.velocity[i], 0.0) - s.margin

    def rows(self, i: int, u0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The CBF rows ``A u ≤ b`` (``(m, d)``, ``(m,)``) of copy i, linearised at ``u₀``."""
        v0, J = self.predict(i, u0)
        return self._rows(self.radius(i), np.clip(np.asarray(u0, np.float64), self.lo, self.hi), v0, J)

    def _rows(self, r: float, u0: np.ndarray, v0: np.ndarray, J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not self.spec.planar:
            return J, np.array([r - v0[0] + J[0] @ u0])
        A = self._normals @ J
        return A, r * math.cos(math.pi / self.spec.facets) - self._normals @ v0 + A @ u0

    def render(self, i: int) -> np.ndarray:
        """A frame of copy i by Gymnasium's own camera (``rgb_array``; MuJoCo needs an OpenGL
        backend: ``MUJOCO_GL=egl`` on a machine without a display)."""
        env = self.envs[i]
        env.render_mode = "rgb_array"
        return env.render()

    def step(self, i: int, u: np.ndarray) -> tuple[np.ndarray, float, bool, float]:
        """``(obs, reward, terminated, cost)`` of one env step with input u."""
        obs, reward, terminated, _, info = self.envs[i].step(np.asarray(u, np.float64))
        v = info["x_velocity"]
        self._components[i, 0] = v
        if self.spec.planar:
            self._components[i, 1] = info["y_velocity"]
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
