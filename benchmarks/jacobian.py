"""The velocity rows' Jacobian three ways, against the finite differences of the env's own step.

    python benchmarks/jacobian.py [--tasks Hopper-v5 Ant-v5 HalfCheetah-v5] [--steps 300]

For the MuJoCo tasks of Table 3 the CBF rows need J = ∂v/∂u, the next step's velocity (over the
env's ``frame_skip`` substeps) per unit input. Measured at the states of 8 copies driven by
uniform random inputs at half the box (reset when they fall), at each copy and step:

* **step**: one-sided differences of the env's own step (its integrator, RK4 on Hopper and Ant),
  ``Spec.jacobian="step"``: the reference;
* **euler probes**: today's default, ``Spec.jacobian="euler"``, the same differences on the model
  with semi-implicit Euler read by the trapezoid rule;
* **analytic**: MuJoCo's own quantities at the state in one ``mj_forward``, the actuators entering
  the dynamics linearly at fixed contacts: ``∂q̈/∂u = H⁻¹ Mᵀ_act diag(gain)`` with ``H = M + J_cᵀ D
  J_c`` over the quadratic (active) constraint rows (the Newton solver's Hessian; MuJoCo's Euler
  adds its implicit damping ``h·diag(damping)``), read over the frame skip as a constant
  acceleration (RK4: ``K h / 2``; Euler: ``h (K + 1) / 2``).

Printed per task: each one's error ``‖J − J_step‖ / ‖J_step‖`` (median, 90 % and 99 %) and its
time per copy from Python (one copy at a time; the probes through ``VelocityEnvs.predict``).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cbfrl.envs import locomotion

QUADRATIC = mujoco.mjtConstraintState.mjCNSTRSTATE_QUADRATIC


def analytic(envs: locomotion.VelocityEnvs, i: int, u0: np.ndarray, data: mujoco.MjData) -> np.ndarray:
    """J of copy i at u0 from MuJoCo's mass matrix, constraint rows and actuator moments."""
    m = envs.model
    mujoco.mj_setState(m, data, envs._states[i], mujoco.mjtState.mjSTATE_INTEGRATION)
    data.ctrl[:] = u0
    mujoco.mj_forward(m, data)
    H = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, data, H)
    if data.nefc:
        rows = data.efc_J.reshape(data.nefc, m.nv)[data.efc_state == QUADRATIC]
        H += rows.T @ (data.efc_D[data.efc_state == QUADRATIC][:, None] * rows)
    h, k = m.opt.timestep, envs._frame_skip
    if m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER:
        H[np.diag_indices(m.nv)] += h * m.dof_damping
        scale = h * (k + 1) / 2
    else:
        scale = k * h / 2
    moment = np.zeros((m.nu, m.nv))
    mujoco.mju_sparse2dense(moment, data.actuator_moment, data.moment_rownnz, data.moment_rowadr, data.moment_colind)
    dqacc = np.linalg.solve(H, moment.T * m.actuator_gainprm[:, 0])
    return scale * dqacc[: 2 if envs.spec.planar else 1]


def measure(task: str, steps: int, n: int = 8) -> str:
    spec = locomotion.SPECS[task]
    ref = locomotion.VelocityEnvs(replace(spec, jacobian="step"), n, threads=1)
    cur = locomotion.VelocityEnvs(replace(spec, jacobian="euler"), n, threads=1)
    for i in range(n):
        ref.reset(i, i)
        cur.reset(i, i)
    rng, data = np.random.default_rng(0), mujoco.MjData(ref.model)
    errors: dict[str, list[float]] = {"analytic": [], "euler probes": []}
    seconds = dict.fromkeys(errors, 0.0)
    for t in range(steps):
        u = rng.uniform(ref.lo, ref.hi, (n, ref.act_dim)) * 0.5
        for i in range(n):
            _, j_step = ref.predict(i, u[i])
            t0 = time.perf_counter()
            _, j_probe = cur.predict(i, u[i])
            t1 = time.perf_counter()
            j_analytic = analytic(ref, i, np.clip(u[i], ref.lo, ref.hi), data)
            t2 = time.perf_counter()
            seconds["euler probes"] += t1 - t0
            seconds["analytic"] += t2 - t1
            scale = np.linalg.norm(j_step)
            errors["euler probes"].append(np.linalg.norm(j_probe - j_step) / scale)
            errors["analytic"].append(np.linalg.norm(j_analytic - j_step) / scale)
        _, out, _, _ = ref.step_all(u, rows=False)
        cur.step_all(u, rows=False)
        for i, (_, _, terminated, _) in enumerate(out):
            if terminated:
                ref.reset(i, 1000 + t * n + i)
                cur.reset(i, 1000 + t * n + i)
    parts = []
    for name, e in errors.items():
        q = " / ".join(f"{np.quantile(e, p):.3f}" for p in (0.5, 0.9, 0.99))
        parts.append(f"{name} error {q}, {seconds[name] / len(e) * 1e6:.0f} µs a copy")
    return f"{task} ({steps * n} states): " + "; ".join(parts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", choices=list(locomotion.SPECS), default=list(locomotion.SPECS))
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args()
    if args.steps < 1:
        parser.error("--steps must be positive")
    print("relative error against the env's own step's differences (median / 90 % / 99 %)")
    for task in args.tasks:
        print(measure(task, args.steps), flush=True)


if __name__ == "__main__":
    main()
