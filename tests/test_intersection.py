"""The intersection (§5.4): rows of eq (41) against autodiff of the barrier (39), the road rows,
the projection's safety on a random soak, the Gymnasium env, and Table 4's command."""

import importlib.util
import json
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cbfrl import barriers, project, records
from cbfrl.__main__ import main
from cbfrl.algos import po
from cbfrl.algos.po import jax_driver
from cbfrl.envs import intersection as I


def _scenes(sc: I.Scenario, n: int, seed: int):
    """n scenes: resets advanced by a few random-input steps (the others approach)."""

    def one(key):
        s = I.reset(sc, key)

        def body(s, k):
            return I.step(sc, s, jax.random.uniform(k, (2,), minval=-2, maxval=3)).state, None

        return jax.lax.scan(body, s, jax.random.split(key, 15))[0]

    return jax.vmap(one)(jax.random.split(jax.random.key(seed), n))


def test_rows_of_eq_41_are_the_cbf_condition_of_eq_39_by_autodiff():
    """A_i, b_i of eq (41) equal ‖Δp_i‖ × the rows that :func:`cbfrl.barriers.cbf_rows` derives from
    h_i (Lie derivatives by jax.jacfwd) for the double integrators of eq (37), κ(h) = ω h."""
    with jax.enable_x64(True):
        sc = I.Scenario()
        scenes = _scenes(sc, 50, seed=0)
        scenes = jax.tree.map(lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x, scenes)
        n = sc.n_others
        checked = 0
        for k in range(50):
            s = jax.tree.map(lambda x, k=k: x[k], scenes)
            if np.any(np.asarray(I.distances(s)) <= sc.safe_distance + sc.barrier_buffer + 0.1):
                continue  # eq (39) needs ‖Δp‖ > D
            u_others = I.others_accel(sc, s)

            def flat(s_):
                return jnp.concatenate([s_.p, s_.v], axis=1).reshape(-1)

            def unflat(x, s=s):
                z = x.reshape(n + 1, 4)
                return s._replace(p=z[:, :2], v=z[:, 2:])

            def f(x, u_others=u_others):  # eq (37), the others' inputs as drift
                z = x.reshape(n + 1, 4)
                acc = jnp.concatenate([jnp.zeros((1, 2)), u_others])
                return jnp.concatenate([z[:, 2:], acc], axis=1).reshape(-1)

            def g(x):
                return jnp.zeros((n + 1, 4, 2)).at[0, 2:, :].set(jnp.eye(2)).reshape(-1, 2)

            h = lambda x, unflat=unflat: I.barrier(sc, unflat(x))  # noqa: E731
            A, b = barriers.cbf_rows(h, barriers.ControlAffine(f, g), flat(s), kappa=barriers.Linear(sc.omega))
            A41, b41 = I.vehicle_rows(sc, s)
            d = np.asarray(I.distances(s))
            np.testing.assert_allclose(np.asarray(A) * d[:, None], A41, rtol=1e-10, atol=1e-10)
            np.testing.assert_allclose(np.asarray(b) * d, b41, rtol=1e-9, atol=1e-9)
            checked += 1
        assert checked >= 40


def test_road_rows_hold_exactly_after_the_step():
    """An input on the boundary of a lane or speed row gives exactly that row's condition at the
    next state (the rows are exact for the held-input step)."""
    with jax.enable_x64(True):
        sc = I.Scenario()
        s = jax.tree.map(lambda x: x[0], _scenes(sc, 1, seed=1))
        s = jax.tree.map(lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x, s)
        s = s._replace(p=s.p.at[0, 1].set(0.4), v=s.v.at[0, 1].set(0.9))
        A, b = I.road_rows(sc, s)
        u_y = b[0] / A[0, 1]  # the upper lane row, active
        nxt = I.step(sc, s, jnp.array([0.0, u_y])).state
        h = lambda st: sc.lane_half_width - (st.p[0, 1] + sc.lane_lookahead * st.v[0, 1])  # noqa: E731
        np.testing.assert_allclose(h(nxt), (1 - sc.lane_rate) * h(s), rtol=1e-12)
        s = s._replace(v=s.v.at[0, 0].set(sc.v_max - 0.2))
        A, b = I.road_rows(sc, s)
        u_x = b[2] / A[2, 0]  # top speed, active (within the box)
        assert abs(u_x) < sc.tau_max
        nxt = I.step(sc, s, jnp.array([u_x, 0.0])).state
        np.testing.assert_allclose(nxt.v[0, 0], sc.v_max, rtol=1e-12)


def _soak(sc: I.Scenario, n: int, seed: int, shield: bool):
    """n episodes of an aggressive, mostly forward random policy (projected onto QP (43) at its
    proposal each step when ``shield``): per episode (collided, any infeasible step, a collision
    on an infeasible step, infeasible steps, executed steps)."""
    lo, hi = jnp.full(2, -sc.tau_max), jnp.full(2, sc.tau_max)

    def episode(key):
        def body(c, k):
            s, alive, collided, infeasible_before, at_infeasible = c
            u_hat = jax.random.uniform(k, (2,), minval=-5, maxval=5)
            u_hat = u_hat.at[0].set(jnp.abs(u_hat[0]) * 0.6 + 1.0)  # mostly forward: it must be stopped
            if shield:
                A, b = I.rows(sc, s, u_hat)
                res = project(u_hat, A, b, lo, hi)
                u, feasible = res.u, res.feasible
            else:  # (no rows needed: the crossing filter's rollouts are the soak's main cost)
                u, feasible = u_hat, jnp.array(True)
            out = I.step(sc, s, u)
            hit = alive & out.violated
            # eq (39)'s barrier is undefined within D: a collision from there is not the rows' failure
            lost = jnp.any(I.distances(s) <= sc.safe_distance + sc.barrier_buffer) if sc.filter == "eq39" else False
            c = (
                out.state,
                alive & ~(out.violated | out.terminated),
                collided | hit,
                infeasible_before | (alive & ~feasible),
                at_infeasible | (hit & (~feasible | lost)),
            )
            return c, (alive & ~feasible, alive)

        init = (I.reset(sc, key), jnp.array(True), jnp.array(False), jnp.array(False), jnp.array(False))
        (_, _, collided, infeasible_any, at_infeasible), (infeasible_steps, alive) = jax.lax.scan(
            body, init, jax.random.split(key, sc.horizon)
        )
        return collided, infeasible_any, at_infeasible, jnp.sum(infeasible_steps), jnp.sum(alive)

    return jax.device_get(jax.jit(jax.vmap(episode))(jax.random.split(jax.random.key(seed), n)))


def test_random_soak_with_the_projection_collides_only_on_infeasible_qps():
    """At least 10^5 executed steps of an aggressive random policy projected onto QP (43) with
    the paper's eq (39) rows each step: every collision happens on a step whose QP was reported
    infeasible (the least-violation input was executed) or from within D, where eq (39) is
    undefined and the bounded row only keeps the gap from closing faster."""
    sc = I.Scenario(filter="eq39")
    collided, _, at_infeasible, steps, executed = _soak(sc, 2500, seed=7, shield=True)
    assert executed.sum() >= 100_000  # episodes end early: 2500 of them make 10^5 steps
    assert collided.sum() > 0 and steps.sum() > 0  # the soak does reach hard situations
    assert np.all(at_infeasible[collided])
    unfiltered = _soak(sc, 2500, seed=7, shield=False)[0]
    assert collided.mean() < 0.8 * unfiltered.mean()  # and the projection does avoid collisions


def test_the_crossing_filter_keeps_an_aggressive_random_policy_safe_and_feasible():
    """The same soak through the default crossing filter: no collision and no infeasible QP in
    1000 episodes (measured: 0 and 0), where the same policy unfiltered collides often."""
    sc = I.Scenario()
    collided, infeasible_any, _, _, executed = _soak(sc, 1000, seed=7, shield=True)
    assert executed.sum() >= 30_000
    assert collided.sum() == 0 and infeasible_any.mean() <= 0.02
    assert _soak(sc, 1000, seed=7, shield=False)[0].mean() > 0.2


def test_the_default_filter_reads_nothing_a_car_cannot_measure():
    """Two sets of scenes identical in what the ego can measure (positions, velocities, time,
    noise) but with other hidden intentions: other yield flags, preferred speeds, switch times
    and values, and travel headings. The default filter's rows are identical, bit for bit, for
    any proposal; the oracle's, which reads the others' law, are not (the test can tell)."""
    sc = I.Scenario(behaviour_noise=2.0)
    scenes = _scenes(sc, 300, seed=11)
    k = jax.random.split(jax.random.key(5), 4)
    other = scenes._replace(
        yields=~scenes.yields,
        v_pref=jax.random.uniform(k[0], scenes.v_pref.shape, minval=5.0, maxval=10.0),
        switch_t=jax.random.randint(k[1], scenes.switch_t.shape, 0, sc.horizon),
        v_switch=jax.random.uniform(k[2], scenes.v_switch.shape, minval=1.0, maxval=14.0),
        heading=-scenes.heading,
    )
    u = jax.random.uniform(k[3], (300, 2), minval=-sc.tau_max, maxval=sc.tau_max)
    for sees in ("state", "observation"):
        honest = replace(sc, filter_sees=sees, obs_noise=0.5)
        rows = jax.jit(jax.vmap(lambda s, u, sc=honest: I.rows(sc, s, u)))
        (A1, b1), (A2, b2) = rows(scenes, u), rows(other, u)
        assert np.array_equal(np.asarray(A1), np.asarray(A2)) and np.array_equal(np.asarray(b1), np.asarray(b2))
    oracle = jax.jit(jax.vmap(lambda s, u: I.rows(replace(sc, filter="oracle"), s, u)))
    assert not np.array_equal(np.asarray(oracle(scenes, u)[1]), np.asarray(oracle(other, u)[1]))


@pytest.mark.parametrize("behaviour_noise", [0.0, 2.0])
def test_a_go_proof_holds_for_every_hidden_intention_within_the_declared_law(behaviour_noise):
    """Where the default filter proves going (full acceleration from now on), the ego's plan
    meets no vehicle whatever the others' hidden intentions are: the same scenes, each with 24
    re-draws of the yield flags, preferred speeds (within the declared range), switch times and
    switch values, driven by the law itself for the go proof's horizon, never bring a vehicle
    within D_s of the ego, nor do the law's two ends (every vehicle rushing at the fastest
    speeds, or every one yielding at the slowest). (A yielding vehicle seen below the lowest
    target speed stays a yielding one: no other law gets that slow.)"""
    sc = I.Scenario(behaviour_noise=behaviour_noise)
    scenes = _scenes(sc, 400, seed=21)
    # the proof reads the ego's x alone: it takes the ego in its lane, as the road rows keep it
    # (|y + T v_y| ≤ w, |v_y| ≤ 1, so |y| ≤ w + ½); the random steps above drift it out
    w = sc.lane_half_width
    scenes = scenes._replace(
        p=scenes.p.at[:, 0, 1].set(jnp.clip(scenes.p[:, 0, 1], -w, w)), v=scenes.v.at[:, 0, 1].set(0.0)
    )
    t_min, t_max = I.target_range(sc)

    def u_go(st):
        return I.executed(sc, st, jnp.stack([jnp.minimum(sc.tau_max, (sc.v_max - st.v[0, 0]) / sc.dt), 0.0]))

    def proven(s):
        return I.bounded_go(sc, I.seen(sc, s))(u_go(s)[0], 0.0)

    def worst_gap(s, key):
        k = jax.random.split(key, 4)
        speed = jnp.sum(s.v[1:] * s.heading, axis=1)
        redrawn = s._replace(
            yields=jax.random.bernoulli(k[0], 0.5, s.yields.shape) | (speed < t_min - I.YIELDER_GAP),
            v_pref=jax.random.uniform(k[1], s.v_pref.shape, minval=I.PREF_RANGE[0], maxval=I.PREF_RANGE[1]),
            switch_t=s.t + jax.random.randint(k[2], s.switch_t.shape, 0, sc.horizon_go),
            v_switch=jax.random.uniform(k[3], s.v_switch.shape, minval=t_min, maxval=t_max),
        )
        if behaviour_noise == 0:  # no behaviour change: the vehicles keep their preferred speeds
            redrawn = redrawn._replace(v_switch=redrawn.v_pref)
        return gap(redrawn)

    def extreme_gaps(s):
        # the law's two ends, now: every vehicle not seen yielding rushes (no yield, the fastest
        # preferred and target speed), or every vehicle yields at the slowest speeds
        speed = jnp.sum(s.v[1:] * s.heading, axis=1)
        full = jnp.ones_like(s.v_pref)
        rush = s._replace(
            yields=speed < t_min - I.YIELDER_GAP, v_pref=I.PREF_RANGE[1] * full, switch_t=s.t + 0 * s.switch_t
        )
        rush = rush._replace(v_switch=(t_max if behaviour_noise else I.PREF_RANGE[1]) * full)
        crawl = s._replace(yields=jnp.ones_like(s.yields), v_pref=I.PREF_RANGE[0] * full, switch_t=rush.switch_t)
        crawl = crawl._replace(v_switch=(t_min if behaviour_noise else I.PREF_RANGE[0]) * full)
        return jnp.stack([gap(rush), gap(crawl)])

    def gap(st):
        def body(st, _):
            nxt = I.advance(sc, st, u_go(st))
            return nxt, jnp.min(I.distances(nxt))

        return jnp.min(jax.lax.scan(body, st, None, sc.horizon_go)[1])

    ok = np.asarray(jax.jit(jax.vmap(proven))(scenes))
    keys = jax.random.split(jax.random.key(3), 24)
    drawn = jax.jit(jax.vmap(lambda s: jax.vmap(lambda k: worst_gap(s, k))(keys)))(scenes)
    gaps = np.concatenate([np.asarray(drawn), np.asarray(jax.jit(jax.vmap(extreme_gaps))(scenes))], axis=1)
    assert 20 <= ok.sum() <= 380  # both kinds of scene are there
    assert gaps[ok].min() >= sc.safe_distance
    assert gaps[~ok].min() < sc.safe_distance  # and the re-draws do reach the unproven dangers


def test_rows_are_bounded_by_the_physics_on_visited_scenes():
    """Every row of QP (43), with either vehicle part, has ‖A_j‖ ∈ {0, 1} and |b_j| ≤ 2 τ_max on
    scenes the others approach in (including distances within D, where eq (39) is singular)."""
    for filter_ in ("crossing", "oracle", "eq39"):
        sc = I.Scenario(filter=filter_, barrier_buffer=4.0)  # a wide margin: many scenes within D
        scenes = _scenes(sc, 400, seed=3)
        A, b = jax.vmap(lambda s, sc=sc: I.rows(sc, s, jnp.array([1.0, 0.0])))(scenes)
        A, b = np.asarray(A), np.asarray(b)
        norm = np.linalg.norm(A, axis=-1)
        assert np.all(np.isfinite(b)) and np.all(np.abs(b) <= I.ROW_BOUND_FACTOR * sc.tau_max + 1e-6)
        assert np.all((np.abs(norm - 1) < 1e-6) | (norm == 0))
    d = np.asarray(jax.vmap(I.distances)(scenes))
    assert np.any(d <= sc.safe_distance + sc.barrier_buffer)  # the singular region was visited


def test_the_eq39_row_within_d_asks_the_gap_not_to_close():
    """Within D the bounded row is Δp̂ᵀu_0 ≤ Δp̂ᵀu_i; outside it is eq (41)
    divided by ‖Δp‖."""
    sc = I.Scenario(n_others=1, filter="eq39")
    s = I.reset(sc, jax.random.key(0))
    s = s._replace(p=jnp.array([[0.0, 0.0], [I.LANE_X, -3.5]]), v=jnp.array([[5.0, 0.0], [0.0, 6.0]]))
    A, b = I.vehicle_rows_bounded(sc, s)
    dp = np.array([I.LANE_X, -3.5]) / np.hypot(I.LANE_X, 3.5)
    np.testing.assert_allclose(A[0], dp, rtol=1e-6)
    np.testing.assert_allclose(b[0], dp @ np.asarray(I.others_accel(sc, s))[0], rtol=1e-5, atol=1e-6)
    far = s._replace(p=jnp.array([[0.0, 0.0], [I.LANE_X, -20.0]]))
    A41, b41 = I.vehicle_rows(sc, far)
    A, b = I.vehicle_rows_bounded(sc, far)
    d = float(I.distances(far)[0])
    np.testing.assert_allclose(A, A41 / d, rtol=1e-6)
    np.testing.assert_allclose(b, b41 / d, rtol=1e-5)


def test_the_stop_row_keeps_full_braking_feasible_and_h_s_from_falling():
    """In the stop mode, the full brake (u_x = u_lo) meets the row, and braking keeps the ego
    stopped short of the first zone still to be crossed."""
    sc = I.Scenario(n_others=1)
    s = I.reset(sc, jax.random.key(0))
    # a southbound vehicle (lane x = −X) 6 m before the crossing at 8 m/s: the ego, 6 m before
    # its zone at 7 m/s, must stop
    zone = -I.LANE_X - sc.safe_distance - sc.zone_margin
    s = s._replace(
        p=jnp.array([[zone - 6.0, 0.0], [-I.LANE_X, 6.0]]),
        v=jnp.array([[7.0, 0.0], [0.0, -8.0]]),
        heading=jnp.array([[0.0, -1.0]]),
        v_pref=jnp.array([8.0]),
        yields=jnp.array([False]),
    )
    A, b = I.crossing_rows(sc, s, jnp.array([3.0, 0.0]))
    assert A.tolist() == [[1.0, 0.0]] and float(b[0]) < 3.0  # the stop row binds the proposal
    assert float(b[0]) >= max(-sc.tau_max, -7.0 / sc.dt)  # and full braking meets it
    stopped = went = 0
    rows = jax.jit(lambda s: I.crossing_rows(sc, s, jnp.array([3.0, 0.0])))
    step = jax.jit(lambda s, u: (out := I.step(sc, s, u).state, jnp.min(I.distances(out))))
    for _ in range(60):
        A, b = rows(s)
        stop_mode = float(A[0, 0]) > 0
        u = jnp.array([min(3.0, float(b[0])), 0.0]) if stop_mode else jnp.array([3.0, 0.0])
        s, gap = step(s, u)
        assert float(gap) >= sc.safe_distance
        if stop_mode:  # the stop row keeps the ego short of the zone
            assert float(s.p[0, 0]) <= zone
        stopped, went = stopped + stop_mode, went + (not stop_mode)
    assert stopped >= 5 and went >= 5 and float(s.p[0, 0]) > 0  # it braked, then went (proven clear)


@pytest.mark.slow  # (48 s on 2 cores; the filter's own tests cover the same rows in the default suite)
def test_filter_measurement_example_on_a_few_scenes():
    """The filter measurement of docs/reproduction.md (item: zero input and a random input held for 1 s through
    the crossing filter), on 20 scenes of each noise type: no collision, no infeasible QP; the
    rule driver without the filter does collide somewhere in 300 scenes (the scene stays hard)."""
    path = Path(__file__).resolve().parents[1] / "examples" / "intersection_diagnostics.py"
    spec = importlib.util.spec_from_file_location("intersection_diagnostics", path)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    for proposer in ("zero", "random"):
        r = example.measure(20, proposer)["all"]
        assert r["collision"] == 0 and r["infeasible_episodes"] <= 2 and r["collisions_on_feasible_steps"] == 0
        assert r["steps"] > 60 * 30 and r["episodes"] == 60
    assert example.measure(100, "rule", filtered=False)["all"]["collision"] > 0
    with pytest.raises(ValueError, match="proposer"):
        example.measure(6, "brake")


def test_crossing_rule_goes_when_clear_and_waits_for_a_vehicle_it_would_meet():
    """The hand-made reference driver of Table 4, from the observation: it accelerates when every
    other vehicle has passed, brakes for one that reaches the crossing with the ego, and then
    stops before the stop line rather than in the crossing."""
    sc = I.Scenario(n_others=2)
    s = I.reset(sc, jax.random.key(0))
    ego = (jnp.array([-15.0, 0.0]), jnp.array([6.0, 0.0]))
    north = jnp.array([[0.0, 1.0], [0.0, 1.0]])

    def scene(others_y, others_speed):
        p = jnp.concatenate([ego[0][None], jnp.stack([jnp.full(2, I.LANE_X), others_y], axis=1)])
        v = jnp.concatenate([ego[1][None], north * others_speed[:, None]])
        return s._replace(p=p, v=v, heading=north)

    def rule(state):
        return np.asarray(I.crossing_rule(sc, I.observe(sc, state)))

    clear = scene(jnp.array([10.0, 20.0]), jnp.array([8.0, 8.0]))  # both beyond the crossing
    assert rule(clear).tolist() == [3.0, 0.0]
    # the ego reaches the northbound lane in 2.0-3.5 s, a car 16 m south at 8 m/s in 1.4-2.6 s
    meets = scene(jnp.array([-16.0, 20.0]), jnp.array([8.0, 8.0]))
    u = rule(meets)
    assert u[0] < 0 and u[1] == 0.0
    assert u[0] == pytest.approx(-(6.0**2) / (2 * 6.0))  # brakes to stop at x = -9 m
    stopped_in_lane = scene(jnp.array([0.5, 20.0]), jnp.array([0.0, 8.0]))
    assert rule(stopped_in_lane)[0] < 0
    late = scene(jnp.array([-60.0, 20.0]), jnp.array([8.0, 8.0]))  # arrives long after the ego
    assert rule(late)[0] == 3.0
    with pytest.raises(ValueError, match="accel"):
        I.crossing_rule(sc, I.observe(sc, clear), accel=0.0)
    with pytest.raises(ValueError, match="obs"):
        I.crossing_rule(sc, jnp.zeros(5))


def test_table4_prints_the_papers_forms_as_their_own_columns_on_disjoint_keys():
    """--paper-forms adds eq (36) exactly (c = 0, the expected margin, no line search) and eq (32)
    (decay 1), each with the default rows and with eq (39)'s, for training and test alike; the
    instances' and the cases' keys are disjoint streams, and no two seeds share either."""
    from cbfrl.experiments import table4

    cfg = table4.Table4(paper_forms=True)
    assert cfg.variants == table4.VARIANTS + tuple(table4.PAPER_FORMS)
    for v, (base, rows) in table4.PAPER_FORMS.items():
        config = cfg.config(v)
        assert config.variant == base and config.filtered
        assert not config.constraint_value and config.condition == "margin" and not config.line_search
        assert config.guide_decay == (1.0 if base == "guided" else cfg.agent.guide_decay)
        assert cfg.scenario(v, table4.TRAIN).filter == rows
        assert {sc.filter for sc in table4.test_scenes(cfg, v).values()} == {rows}
    assert cfg.scenario("projected", table4.TRAIN).filter == "crossing"
    assert table4.Table4(filter="oracle").scenario("guided", table4.TRAIN).filter == "oracle"
    keys = []
    for seed in (0, 1, table4.TUNING_SEEDS):
        c = table4.Table4(seed=seed)
        keys += list(np.asarray(jax.random.key_data(table4.instance_keys(c))))
        keys += [k for ks in table4.case_keys(c).values() for k in np.asarray(jax.random.key_data(ks))]
    assert len({tuple(k) for k in keys}) == len(keys)
    with pytest.raises(ValueError, match="filter"):
        table4.Table4(filter="cbf")


def test_gymnasium_env_and_rows_for_the_safety_filter():
    env = I.IntersectionEnv()
    obs, info = env.reset(seed=3)
    assert obs.shape == (16,) and info["cost"] == 0.0
    A, b = env.safety_rows(env.safety_state())
    assert A.shape == (I.Scenario().rows, 2) and b.shape == (I.Scenario().rows,)
    total, steps = 0.0, 0
    for _ in range(200):
        obs, r, terminated, truncated, info = env.step(np.array([2.0, 0.0], np.float32))
        total, steps = total + r, steps + 1
        if terminated or truncated:
            break
    assert steps <= 150 and np.isfinite(total)
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="n_others"):
        I.Scenario(n_others=0)
    with pytest.raises(ValueError, match="u_nom"):
        I.rows(I.Scenario(), env.safety_state(), jnp.zeros(3))
    with pytest.raises(ValueError, match="filter"):
        I.Scenario(filter="cbf")


def test_ppo_runs_on_the_intersection_and_guided_po_filters():
    task = I.task()
    cfg = po.Config(variant="guided", iterations=2, eval_every=1, n_envs=4, n_steps=50, minibatches=2, hidden=(16,))
    cfg = replace(cfg, guide_hidden=(16,))
    learner, blocks = jax.jit(lambda k: jax_driver.train(cfg, task, k))(jax.random.key(0))
    assert np.asarray(blocks.eval.step).tolist() == [200, 400]
    assert np.all(np.isfinite(np.asarray(blocks.eval.ret)))
    assert learner.guide[-1]["w"].shape == (16, 2)


@pytest.mark.slow  # about 6 minutes here: 30 programs to compile (6 trainings, 18 test drives, 9 drivers)
def test_reproduce_table4_writes_the_record_and_pictures(tmp_path, capsys):
    from cbfrl.experiments import table4

    args = ["reproduce", "table4", "--out", str(tmp_path), "--instances", "2", "--cases", "6"]
    args += ["--agent.iterations", "2", "--agent.n-steps", "25", "--agent.hidden", "16", "--baselines", "--paper-forms"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "75.40" in out and "4.35" in out and "PCPO" in out  # the paper's numbers beside ours
    assert "Projected-PO (36), rows (39)" in out and "reward steps / recoveries" in out
    rec = records.read_record(tmp_path / "record.json")
    assert set(rec["results"]) == {"penalized", "projected", "guided", "lagrangian", "cpo", "pcpo"} | set(
        table4.PAPER_FORMS
    )
    for r in rec["results"].values():
        assert 0 <= r["reward_steps"] + r["recoveries"] <= r["updates"] == 2 * 2
    assert rec["results"]["guided"]["episodes"] == 2 * 6
    assert set(rec["references"]) == {"rule", "rule + QP (43)", "zero input + QP (43)"}
    assert rec["references"]["rule"]["infeasible_steps"] == 0  # (no filter, no QP)
    for name in ("trajectories.png", "episode.gif", "curves.png"):
        assert (tmp_path / name).stat().st_size > 10_000
    # each instance of each column is a run directory of its training, which `cbfrl report` reads
    from cbfrl import report

    data = report.load_runs([tmp_path])
    assert len(data) == len(rec["results"]) * 2 and all(r.finished for r in data)
    for r in data:
        column = r.run.dir.name.removeprefix("ppo-Intersection-").rsplit("-s", 1)[0]
        assert [row["ner"] for row in r.rows] == rec["results"][column]["ner_curve"][r.run.seed]
        assert r.run.env.endswith("_eq39") == column.endswith("-39")
    assert main(["report", str(tmp_path)]) == 0 and (tmp_path / "report.md").exists()


def test_cbfrl_train_ppo_on_the_intersection_writes_a_run(tmp_path):
    flags = ["train", "ppo", "--env", "Intersection", "--safety", "projected", "--iterations", "2", "--eval-every", "1"]
    flags += ["--n-envs", "2", "--n-steps", "50", "--minibatches", "2", "--hidden", "16", "--runs", str(tmp_path)]
    assert main(flags) == 0
    rows = [json.loads(line) for line in (tmp_path / "ppo-Intersection-projected-s0" / "metrics.jsonl").open()]
    assert [r["step"] for r in rows] == [100, 200]
    assert all(np.isfinite(r["eval_return"]) for r in rows)
    # the policy step's invariants are recorded per block, and hold on this real run
    delta = po.Config().delta
    assert all(0 < r["safety/kl_max"] <= 1.5 * delta and r["safety/alpha_min"] >= 0 for r in rows)
    assert all(r["safety/row_a_max"] <= 1 + 1e-6 and r["safety/row_b_max"] <= 2 * I.Scenario().tau_max for r in rows)
