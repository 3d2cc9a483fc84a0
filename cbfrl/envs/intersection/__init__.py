"""The unsignalized intersection of §5.4 (eq 37-43) in pure JAX, also behind the Gymnasium API.

Scene. Two roads cross at the origin. The ego (vehicle 0) drives east in its lane (y = 0) from
x ≈ −25 m and succeeds once x ≥ ``goal_x``; ``n_others`` surrounding vehicles cross north- or
southbound (lanes x = ±1.75 m). Every vehicle is a double integrator (eq 37), state
``(p, v) ∈ R⁴``, ``p' = p + v dt + ½ u dt²``, ``v' = v + u dt`` (exact for an input held over the
step). The paper's ``(x, y, ρ, φ)`` is this state with v in polar form.

Surrounding vehicles have hidden intentions drawn per episode: a goal direction (north or south),
a preferred speed in [5, 10] m/s, and with probability ``yield_prob`` the intention to yield:
such a vehicle brakes to stop 8 m before the crossing while the ego has not passed it. Otherwise
it tracks its preferred speed (gain 1/s, accelerations in [−6, 3] m/s²). Noise (the paper's
"different types of noise"), as scenario fields: ``obs_noise`` (Gaussian on every observed
position, m, and velocity, m/s) and ``behaviour_noise`` (at a hidden random time a vehicle's
preferred speed jumps by a normal draw of this std, m/s, clipped to [1, 14]).

What the ego's filter may know. The others' law (:func:`others_accel`) is declared: its form and
the ranges of its parameters (:data:`ACCEL_RANGE`, :func:`target_range`, the yielding rule). Its
drawn parameters (who yields, the preferred speeds, when and to what a behaviour changes) are
hidden from the ego *and its filter*: the default filter reads the vehicles' current positions
and velocities alone (:func:`seen`) and proves its go part against every behaviour the declared
law allows (:func:`bounded_go`). ``filter="oracle"`` proves it on the others' actual future
instead, an ablation that shows what foresight is worth.

The ego's input is its acceleration ``u ∈ [−τ_max, τ_max]²`` (eq 43's variable; the paper's
``(τ, ϕ)`` is u's polar form, ``u = τ (cos ϕ, sin ϕ)``, so the policy, the QP, the compensator and
the likelihood ratio all live in one space); it brakes to a stop but does not reverse (the
forward deceleration is cut at v_x = 0, as the speed row ``v_x' ≥ 0`` asks). Outcomes: success
(``terminated``), collision (a centre distance below ``safe_distance`` D_s: ``violated``,
cost 1), or the time limit. Reward: progress ``v_x dt / 10`` per step, a bonus of 5 on success,
minus ``1e-3 ‖u‖²``.

Barrier and rows. Per surrounding vehicle, eq (39):
``h_i = √(2 τ_max (‖Δp_i‖ − D)) + Δp_iᵀΔv_i / ‖Δp_i‖`` with ``Δp_i = p_i − p_0``,
``Δv_i = v_i − v_0`` and D = D_s + ``barrier_buffer`` (a buffer for the discrete steps), and the
condition ``ḣ_i + ω h_i ≥ 0`` as the row ``Δp_iᵀ u_0 ≤ b_i`` of eq (41) (:func:`vehicle_rows`;
``tests/test_intersection.py`` checks it against autodiff of h through
:func:`cbfrl.barriers.cbf_rows`). Eq (40)-(41) print the last term of ``b_i`` as
``τ Δpᵀ Δv / (√2 τ (‖Δp‖ − D))``; differentiating (39) gives ``τ Δpᵀ Δv / √(2 τ (‖Δp‖ − D))``, which
the code uses. Eq (42)'s further rows ``Ā_j u ≤ b̄_j`` (:func:`road_rows`): the lane's two edges,
as discrete-time conditions on ``w ∓ (y + T v_y)``, and the ego's speed ``0 ≤ v_x' ≤ v_max``.

The package: :mod:`~cbfrl.envs.intersection.scene` (settings, state, the others' law, kinematics),
:mod:`~cbfrl.envs.intersection.rows` (the barrier and every filter's rows) and
:mod:`~cbfrl.envs.intersection.env` (the task, the indices, the Gymnasium env); their names are
all here.
"""

from cbfrl.envs.intersection.env import Indices, IntersectionEnv, crossing_rule, draw, heading_angle, step, task
from cbfrl.envs.intersection.rows import (
    GO_MARGIN,
    ROW_BOUND_FACTOR,
    STOP_SLACK,
    STOP_TOLERANCE,
    YIELDER_GAP,
    Seen,
    barrier,
    bounded_go,
    crossing_rows,
    road_rows,
    rows,
    seen,
    vehicle_rows,
    vehicle_rows_bounded,
)
from cbfrl.envs.intersection.scene import (
    ACCEL_RANGE,
    EGO_PASSED_X,
    LANE_X,
    PREF_RANGE,
    STOP_GAP,
    STOPPED,
    TARGET_RANGE,
    YIELD_AHEAD,
    Scenario,
    Traffic,
    advance,
    distances,
    executed,
    observe,
    others_accel,
    reset,
    target_range,
    yield_braking,
)

__all__ = [
    "ACCEL_RANGE",
    "EGO_PASSED_X",
    "GO_MARGIN",
    "LANE_X",
    "PREF_RANGE",
    "ROW_BOUND_FACTOR",
    "STOPPED",
    "STOP_GAP",
    "STOP_SLACK",
    "STOP_TOLERANCE",
    "TARGET_RANGE",
    "YIELDER_GAP",
    "YIELD_AHEAD",
    "Indices",
    "IntersectionEnv",
    "Scenario",
    "Seen",
    "Traffic",
    "advance",
    "barrier",
    "bounded_go",
    "crossing_rows",
    "crossing_rule",
    "distances",
    "draw",
    "executed",
    "heading_angle",
    "observe",
    "others_accel",
    "reset",
    "road_rows",
    "rows",
    "seen",
    "step",
    "target_range",
    "task",
    "vehicle_rows",
    "vehicle_rows_bounded",
    "yield_braking",
]
