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
the env's own), stepped together as the simulations of one ``mujoco.batch.Batch``.
(``mujoco.mjd_transitionFD`` refuses RK4 and would need composing over the frame skip.) By
default (``Spec.jacobian="euler"``) the probes step the model with semi-implicit Euler instead of
Hopper's and Ant's RK4, a quarter of the cost, and read the displacement by the trapezoid rule,
which removes Euler's bias (see :meth:`VelocityEnvs._probes`); ``"step"`` differences the env's
own step.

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
import os
import threading
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Literal, NamedTuple

import gymnasium as gym
import mujoco
import mujoco.batch
import numpy as np

from cbfrl.cache import usable_cpus
from cbfrl.checks import check_literals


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
    trapezoid rule, a quarter of RK4's cost per probe (measured in docs/measurements.md). v(u₀) is the
    env's own step either way."""
    horizon: int = 1000

    def __post_init__(self):
        check_literals(self)
        checks = {
            "v_max": self.v_max > 0,
            "r_high": self.r_high > self.r_low,
            "r_unconstrained": self.r_unconstrained >= self.r_high,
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
        """The number of CBF rows per state."""
        return self.facets if self.planar else 1

    def make(self, n: int, threads: int | None = None) -> VelocityEnvs:
        """``n`` fresh copies of the task (a :class:`~cbfrl.envs.base.HostTask`'s envs), stepped in
        ``threads`` threads (:func:`default_threads` when None)."""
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


class _Readout(NamedTuple):
    """Gymnasium's step after its engine call, for many copies at once (:func:`_readout`)."""

    formulas: Callable[..., tuple[np.ndarray, np.ndarray, np.ndarray]]
    """``(qpos (n, nq), qvel (n, nv), cfrc_ext (n, nbody, 6) or None, velocity (n, c), u (n, d))
    → (obs, reward, terminated)``."""
    contacts: bool
    """The formulas read ``cfrc_ext``, which MuJoCo computes only in ``mj_rnePostConstraint``."""


def _readout(env: gym.Env) -> _Readout | None:
    """Gymnasium v5's observation, reward and termination of Hopper, HalfCheetah and Ant as array
    formulas over copies, with the env's own settings; None for any other env. They repeat the
    env's own float operations in its order, so they agree bit for bit with its ``step``, which
    :class:`VelocityEnvs` checks on each build before it uses them (a Gymnasium release that
    changed them would fail the check, and its own step would be used)."""
    name = type(env).__module__.rsplit(".", 1)[-1]
    e = env
    if name == "hopper_v5":
        (s_lo, s_hi), (z_lo, z_hi), (a_lo, a_hi) = e._healthy_state_range, e._healthy_z_range, e._healthy_angle_range

        def hopper(qpos, qvel, cfrc, v, u):
            obs = np.concatenate(
                [qpos[:, 1:] if e._exclude_current_positions_from_observation else qpos, np.clip(qvel, -10, 10)], axis=1
            )
            state = np.concatenate([qpos, qvel], axis=1)[:, 2:]
            z, angle = qpos[:, 1], qpos[:, 2]
            healthy = (
                np.all((s_lo < state) & (state < s_hi), axis=1)
                & (z_lo < z)
                & (z < z_hi)
                & (a_lo < angle)
                & (angle < a_hi)
            )
            rewards = e._forward_reward_weight * v[:, 0] + healthy * e._healthy_reward
            reward = rewards - e._ctrl_cost_weight * np.sum(np.square(u), axis=1)
            return obs, reward, ~healthy & e._terminate_when_unhealthy

        return _Readout(hopper, False)
    if name == "half_cheetah_v5":

        def half_cheetah(qpos, qvel, cfrc, v, u):
            obs = np.concatenate([qpos[:, 1:] if e._exclude_current_positions_from_observation else qpos, qvel], axis=1)
            reward = e._forward_reward_weight * v[:, 0] - e._ctrl_cost_weight * np.sum(np.square(u), axis=1)
            return obs, reward, np.zeros(len(qpos), bool)

        return _Readout(half_cheetah, False)
    if name == "ant_v5":
        (f_lo, f_hi), (z_lo, z_hi) = e._contact_force_range, e._healthy_z_range

        def ant(qpos, qvel, cfrc, v, u):
            forces = np.clip(cfrc, f_lo, f_hi)
            parts = [qpos[:, 2:] if e._exclude_current_positions_from_observation else qpos, qvel]
            if e._include_cfrc_ext_in_observation:
                parts.append(forces[:, 1:].reshape(len(qpos), -1))
            state = np.concatenate([qpos, qvel], axis=1)
            healthy = np.isfinite(state).all(axis=1) & (z_lo <= state[:, 2]) & (state[:, 2] <= z_hi)
            rewards = v[:, 0] * e._forward_reward_weight + healthy * e._healthy_reward
            ctrl = e._ctrl_cost_weight * np.sum(np.square(u), axis=1)
            contact = e._contact_cost_weight * np.sum(np.square(forces).reshape(len(qpos), -1), axis=1)
            return np.concatenate(parts, axis=1), rewards - (ctrl + contact), ~healthy & e._terminate_when_unhealthy

        return _Readout(ant, True)
    return None


THREADS_ENV = "CBFRL_MUJOCO_THREADS"
"""The environment variable that sets :func:`default_threads`."""


def default_threads() -> int:
    """Threads for the engine's steps and probes: 2 where this process may run on 2 CPUs or more,
    else 1 (``CBFRL_MUJOCO_THREADS`` overrides)."""
    value = os.environ.get(THREADS_ENV)
    if value is not None:
        if not value.isdigit() or int(value) < 1:
            raise ValueError(f"{THREADS_ENV} must be a positive integer, got {value!r}")
        return int(value)
    return min(2, usable_cpus())


_AGREES: dict[str, bool] = {}
"""Per task, whether :class:`_Readout`'s batched step reproduced Gymnasium's own in this process."""

_INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION


class VelocityEnvs:
    """``n`` copies of one task, stepped together on the host, with their CBF rows.

    The copies are the simulations of one ``mujoco.batch.Batch``: each copy's state is its row
    (MuJoCo's integration state), stepped by the engine's own ``mj_step`` on the batch's thread
    pool; the observation, reward and termination are Gymnasium v5's (:func:`_readout`, the same
    float operations), so each copy is its unwrapped Gymnasium env to the bit. The Gymnasium envs
    themselves reset the copies (their own random initial states) and render them. This class
    counts the time limit, reports the cost, and keeps v(x) for the barrier. Its state per copy
    (:meth:`snapshot`) is plain arrays, for checkpoints."""

    def __init__(self, spec: Spec, n: int, threads: int | None = None):
        """``threads``: how many threads step the copies' engines and the probes
        (:func:`default_threads` when None). The results do not depend on the number."""
        if n < 1:
            raise ValueError(f"need n ≥ 1 envs, got {n}")
        threads = default_threads() if threads is None else threads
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
        angles = 2 * np.pi * np.arange(spec.facets) / spec.facets
        self._normals = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        self._frame_skip = self.envs[0].frame_skip
        self._readout = _readout(self.envs[0])
        # the copies: Ant's readout needs each copy's whole MjData after its step (for the contact
        # forces of mj_rnePostConstraint), which only a persistent batch keeps
        contacts = self._readout is not None and self._readout.contacts
        self._batch = mujoco.batch.Batch(self.model, n, nthread=threads, persistent=contacts)
        if self._batch.nstate != mujoco.mj_stateSize(self.model, _INTEGRATION):
            raise RuntimeError(
                "this MuJoCo's batch rows are not its integration state (a MuJoCo release cbfrl does not know?)"
            )
        self._states = self._batch.state  # (n, nstate): each copy's integration state, the truth
        self._qpos, self._qvel, self._ctrl = (self._batch.bind(f) for f in ("qpos", "qvel", "ctrl"))
        self._xpos_out = self._batch.bind("xpos")  # the last step's body positions (read-only)
        self._xpos = np.zeros((n, *self._probe.xpos.shape))
        """Per copy, the body positions Gymnasium differences next (its last substep's, as after any
        step; the reset's after a reset): the batch's output is only the last call's."""
        self._scratch = mujoco.MjData(self.model) if contacts else None
        self._prober: mujoco.batch.Batch | None = None  # the probes' simulations, made on first use
        self._probed: dict[str, np.ndarray] = {}  # and their fields
        for i in range(n):  # each copy starts as its fresh env (the same state until its reset)
            self._save(i)
        if self._readout is not None and not self._readout_agrees():
            warnings.warn(
                f"Gymnasium's {spec.env_id} step differs from cbfrl's batched formulas for it (a Gymnasium "
                f"release this cbfrl does not know?); its envs step one at a time through Gymnasium's own step",
                RuntimeWarning,
                stacklevel=2,
            )
            self._readout = None

    def _save(self, i: int) -> None:
        """Copy i's row and positions from its Gymnasium env's ``MjData``."""
        data = self.envs[i].data
        mujoco.mj_getState(self.model, data, self._states[i], _INTEGRATION)
        self._xpos[i] = data.xpos

    def _load(self, i: int) -> mujoco.MjData:
        """Copy i's Gymnasium env's ``MjData`` set to the copy's row and positions."""
        data = self.envs[i].data
        mujoco.mj_setState(self.model, data, self._states[i], _INTEGRATION)
        data.xpos[:] = self._xpos[i]
        return data

    def _readout_agrees(self, steps: int = 40) -> bool:
        """Whether the batched step reproduces Gymnasium's own bit for bit: copy 0 and a fresh env
        from the same seed under the same random inputs (once per task and process; copy 0 is put
        back as it was)."""
        if self.spec.env_id in _AGREES:
            return _AGREES[self.spec.env_id]
        with quiet_deprecations():
            reference = gym.make(self.spec.env_id).unwrapped
        snap = self.snapshot(0)
        rng, agrees = np.random.default_rng(0), True
        for seed in (0, 1):
            reference.reset(seed=seed)
            self.reset(0, seed)
            for _ in range(steps):
                u = rng.uniform(self.lo, self.hi)
                obs, reward, terminated, _, info = reference.step(u)
                (mine, r, t, _), components = self._advance(np.array([0]), u[None])[0], self._components[0]
                agrees &= bool(np.array_equal(obs, mine) and reward == r and terminated == t)
                agrees &= bool(np.array_equal(components, self._info_components(info)))
        reference.close()
        self.restore(0, snap)
        self.velocity[0], self._components[0] = 0.0, 0.0
        _AGREES[self.spec.env_id] = agrees
        return agrees

    def _info_components(self, info: dict) -> list[float]:
        """The velocity components of a Gymnasium step's ``info``, as :attr:`_components` holds them."""
        return [info["x_velocity"]] + ([info["y_velocity"]] if self.spec.planar else [])

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, i: int, seed: int) -> np.ndarray:
        """Copy i's next episode, from its Gymnasium env's own reset (its random initial state)."""
        obs, _ = self.envs[i].reset(seed=int(seed))
        self._save(i)
        self.velocity[i] = 0.0
        self._components[i] = 0.0
        return obs

    def _position(self, data: mujoco.MjData) -> np.ndarray:
        # what Gymnasium's step differences: qpos[0], or the torso's (last-substep) position
        return data.qpos[:1].copy() if self._body is None else data.xpos[self._body, :2].copy()

    def _positions(self, copies: np.ndarray) -> np.ndarray:
        """:meth:`_position` of each of ``copies`` now: ``(len(copies), c)``."""
        return self._qpos[copies, :1] if self._body is None else self._xpos[copies, self._body, :2]

    def _displacement_velocity(self, i: int, u: np.ndarray, model: mujoco.MjModel | None = None) -> np.ndarray:
        """The velocity the env's next step would have under input u, from a copy of its state
        (stepped by ``model``: the env's own by default)."""
        model = self.model if model is None else model
        mujoco.mj_setState(model, self._probe, self._states[i], _INTEGRATION)
        self._probe.ctrl[:] = u
        mujoco.mj_step(model, self._probe, nstep=self._frame_skip)
        return (self._position(self._probe) - self._positions(np.array([i]))[0]) / self.dt

    def predict(self, i: int, u0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(v(u₀), J)``: the next step's velocity (1 or 2 components) and its Jacobian in u."""
        u0 = np.clip(np.asarray(u0, np.float64), self.lo, self.hi)[None]
        steps = self._steps(u0)
        moved, base = self._probes(u0, steps, np.array([i]))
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

    @property
    def _per_copy(self) -> int:
        """Probes per copy: one per input, and a base probe at u₀ on the Euler model."""
        return self.act_dim + (self._fd_model is not self.model)

    def _probes(self, u0: np.ndarray, steps: np.ndarray, copies: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The Jacobian's probes from the current states of ``copies`` (``u0, steps: (n, d)``):
        ``(n, d, c)`` velocity readings with input k moved by ``steps[:, k]``, and ``(n, c)`` at u₀
        itself when the probes' model is not the env's (None otherwise: the env's step at u₀ is
        that probe). Only their differences are used.

        The probes are the simulations of a second batch (of the probes' model), started from
        copies of the rows and stepped in one call. On the Euler model of an RK4 env the
        displacement is read by the trapezoid rule, ``x_k − h (ẋ_k − ẋ_0) / 2``: semi-implicit
        Euler moves the position by the *new* velocity, which over k substeps overstates the
        response to a constant acceleration by (k + 1)/k, while RK4, like the trapezoid rule, is
        exact for it (measured on Hopper: J within 0.5 % of RK4's, against 25 % uncorrected)."""
        model, (n, d), p, c = self._fd_model, u0.shape, self._per_copy, self._components.shape[1]
        if self._prober is None:
            self._prober = mujoco.batch.Batch(model, len(self) * p, nthread=self._threads)
            # bound before the first step: an output (xpos) is copied out only once bound
            self._probed = {field: self._prober.bind(field) for field in ("ctrl", "qpos", "qvel", "xpos")}
        prober, probed, rows = self._prober, self._probed, n * p
        inputs = u0[:, None] + steps[:, :, None] * np.eye(d)  # probe k of a copy moves its input k
        if model is not self.model:
            inputs = np.concatenate([inputs, u0[:, None]], axis=1)  # and a base probe at u₀
        prober.state[:rows] = np.repeat(self._states[copies], p, axis=0)
        probed["ctrl"][:rows] = inputs.reshape(rows, d)  # held over the substeps
        prober.step(None if rows == prober.nsim else np.arange(rows), nstep=self._frame_skip)
        if model is self.model and self.spec.planar:  # Ant's torso: its last substep's position
            x0 = np.repeat(self._xpos[copies, self._body, :2], p, axis=0)
            x = probed["xpos"][:rows, self._body, :2]
        else:  # the root's first c coordinates (Hopper's x; Ant's free joint x, y, whose qvel is world-frame)
            x0, x = np.repeat(self._qpos[copies, :c], p, axis=0), probed["qpos"][:rows, :c]
            if model is not self.model:
                xdot0 = np.repeat(self._qvel[copies, :c], p, axis=0)
                x = x - model.opt.timestep * (probed["qvel"][:rows, :c] - xdot0) / 2
        v = ((x - x0) / self.dt).reshape(n, p, c)
        return (v, None) if model is self.model else (v[:, :d], v[:, d])

    def step_all(
        self,
        u0: np.ndarray,
        choose: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        rows: bool = True,
    ) -> tuple[np.ndarray, list[tuple[np.ndarray, float, bool, float]], np.ndarray, np.ndarray]:
        """Step every copy at its proposal ``u0: (n, d)`` (clipped to the box), with its CBF rows
        there; where ``choose(A, b)`` returns another input, that one is executed instead.
        ``rows=False``: no rows (no probes; ``A: (n, 0, d)``), ``choose`` not called.

        The same rows as :meth:`rows` at ``u₀``, for d probes a copy instead of d + 1: the step at
        u₀ itself is the executed one (the model's v(u₀) is that step's velocity, bit for bit), and
        the copies whose chosen input differs are put back to their states before the step and
        stepped again. Returns ``(u, [(obs, reward, terminated, cost)] per copy, A, b)``, ``u``
        the executed inputs, ``A: (n, m, d)``, ``b: (n, m)``."""
        u0 = np.clip(np.asarray(u0, np.float64), self.lo, self.hi)
        n = len(self)
        if u0.shape != (n, self.act_dim):
            raise ValueError(f"u0 must have shape {(n, self.act_dim)}, got {u0.shape}")
        everyone = np.arange(n)
        if not rows:
            return u0, self._advance(everyone, u0), np.zeros((n, 0, self.act_dim)), np.zeros((n, 0))
        steps = self._steps(u0)
        radius = np.array([self.radius(i) for i in range(n)])  # from v(x) before the step
        before = (self._states.copy(), self._xpos.copy(), self.velocity.copy()) if choose is not None else None
        moved, base = self._probes(u0, steps, everyone)  # from the states before the step
        out = self._advance(everyone, u0)
        v0 = self._components.copy()
        J = self._jacobian(moved, v0 if base is None else base, steps)
        rows_ = [self._rows(radius[i], u0[i], v0[i], J[i]) for i in range(n)]
        A, b = np.stack([r[0] for r in rows_]), np.stack([r[1] for r in rows_])
        u = u0
        if choose is not None:
            u = np.array(choose(A, b), np.float64).reshape(u0.shape)
            changed = np.flatnonzero(np.any(u != u0, axis=1))
            self._states[changed], self._xpos[changed], self.velocity[changed] = (x[changed] for x in before)
            for i, again in zip(changed, self._advance(changed, u[changed]), strict=True):
                out[i] = again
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
        mujoco.mj_forward(self.model, self._load(i))  # the scene of the copy's state
        env.render_mode = "rgb_array"
        return env.render()

    def step(self, i: int, u: np.ndarray) -> tuple[np.ndarray, float, bool, float]:
        """``(obs, reward, terminated, cost)`` of one env step with input u."""
        u = np.asarray(u, np.float64)
        if u.shape != (self.act_dim,):
            raise ValueError(f"u must have shape {(self.act_dim,)}, got {u.shape}")
        return self._advance(np.array([i]), u[None])[0]

    def _advance(self, copies: np.ndarray, u: np.ndarray) -> list[tuple[np.ndarray, float, bool, float]]:
        """Step ``copies`` (sorted) with inputs ``u: (len(copies), d)``, as Gymnasium's step does
        each (its ``do_simulation``: the input, ``frame_skip`` engine steps, and the forces
        ``cfrc_ext`` where the readout reads them): one call of the batch, then one
        :class:`_Readout` for all of them; through each env's own step where the readout is None."""
        if len(copies) == 0:
            return []
        if self._readout is None:
            out = []
            for j, i in enumerate(copies):
                self._load(i)
                obs, reward, terminated, _, info = self.envs[i].step(u[j])
                self._save(i)
                self._components[i] = self._info_components(info)
                out.append((obs, float(reward), bool(terminated)))
        else:
            before = self._positions(copies)
            self._ctrl[copies] = u
            self._batch.step(None if len(copies) == len(self) else copies, nstep=self._frame_skip)
            self._xpos[copies] = self._xpos_out[copies]
            v = (self._positions(copies) - before) / self.dt
            self._components[copies] = v
            cfrc = np.stack([self._contact_forces(i) for i in copies]) if self._readout.contacts else None
            obs, reward, terminated = self._readout.formulas(self._qpos[copies], self._qvel[copies], cfrc, v, u)
            out = [(obs[j], float(reward[j]), bool(terminated[j])) for j in range(len(copies))]
        results = []
        for j, i in enumerate(copies):
            # math.hypot, as the drivers always measured the planar speed
            speed = math.hypot(*self._components[i]) if self.spec.planar else float(self._components[i, 0])
            self.velocity[i] = speed
            results.append((*out[j], float(speed > self.spec.v_max)))
        return results

    def _contact_forces(self, i: int) -> np.ndarray:
        """Copy i's ``cfrc_ext`` after its last step: Gymnasium's ``mj_rnePostConstraint`` on the
        copy's whole ``MjData`` (a persistent batch's, copied out)."""
        self._batch.get_data(int(i), self._scratch)
        mujoco.mj_rnePostConstraint(self.model, self._scratch)
        return self._scratch.cfrc_ext.copy()

    def snapshot(self, i: int) -> dict[str, np.ndarray]:
        """Copy i's state as arrays: MuJoCo's integration state, the body positions Gymnasium
        differences next (stale by a substep, as after any step), and v(x)."""
        return {"physics": self._states[i].copy(), "xpos": self._xpos[i].copy(), "velocity": np.array(self.velocity[i])}

    def restore(self, i: int, snap: dict[str, np.ndarray]) -> None:
        self._states[i] = np.asarray(snap["physics"], np.float64)
        self._xpos[i] = snap["xpos"]
        self.velocity[i] = float(snap["velocity"])


class Floor(NamedTuple):
    """A constant policy's evaluation on a task (:func:`zero_input_floor`)."""

    returns: np.ndarray
    """Each episode's return."""
    costs: np.ndarray
    """Each episode's cost (steps over the limit)."""
    lengths: np.ndarray
    """Each episode's length (at most the horizon; Hopper and Ant end when they fall)."""

    @property
    def ret(self) -> float:
        return float(np.mean(self.returns))

    def ner(self, spec: Spec) -> float:
        """The mean return's NER on ``spec``'s normaliser."""
        return float((self.ret - spec.r_low) / (spec.r_high - spec.r_low))


def zero_input_floor(spec: Spec, episodes: int = 10, first_seed: int = 0) -> Floor:
    """The zero-input policy's episodes (u = 0 at every step; reset seeds ``first_seed, …``): the
    return a policy earns by doing nothing, which a learned policy has to beat to have learned to
    move (Hopper and Ant are paid for staying up, so it is far from R_low)."""
    if episodes < 1:
        raise ValueError(f"episodes must be ≥ 1, got {episodes}")
    envs = spec.make(episodes, threads=1)
    for i in range(episodes):
        envs.reset(i, first_seed + i)
    returns, costs, lengths = np.zeros(episodes), np.zeros(episodes), np.zeros(episodes, int)
    alive = np.ones(episodes, bool)
    for _ in range(spec.horizon):
        _, out, _, _ = envs.step_all(np.zeros((episodes, envs.act_dim)), rows=False)
        for i, (_, reward, terminated, cost) in enumerate(out):
            if alive[i]:
                returns[i] += reward
                costs[i] += cost
                lengths[i] += 1
                alive[i] = not terminated
        if not alive.any():
            break
    return Floor(returns, costs, lengths)
