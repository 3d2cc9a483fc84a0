"""PPO pieces (GAE, Gaussian KL, the normaliser), the CBF shield, and a short learning check."""

from dataclasses import replace

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from cbfrl import nets
from cbfrl.algos import po
from cbfrl.algos.po import jax_driver, losses, networks, steps, updates
from cbfrl.envs import control


def test_gae_matches_a_hand_written_loop():
    rng = np.random.default_rng(0)
    T, E, gamma, lam = 30, 3, 0.97, 0.9
    r, v, v_next = (rng.normal(size=(T, E)) for _ in range(3))
    terminal = rng.random((T, E)) < 0.1
    done = terminal | (rng.random((T, E)) < 0.1)  # some time-limit ends: bootstrap, but cut
    want = np.zeros((T, E))
    for e in range(E):
        adv = 0.0
        for t in reversed(range(T)):
            delta = r[t, e] + gamma * v_next[t, e] * (not terminal[t, e]) - v[t, e]
            adv = delta + gamma * lam * (not done[t, e]) * adv
            want[t, e] = adv
    got = losses.gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(v_next), terminal * 1.0, done * 1.0, gamma, lam)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)


def test_gaussian_kl_and_log_prob():
    rng = np.random.default_rng(1)
    mp, mq, sp, sq = rng.normal(size=2), rng.normal(size=2), rng.normal(size=2) * 0.3, rng.normal(size=2) * 0.3
    a = mp + np.exp(sp) * rng.normal(size=(400_000, 2))
    mc = np.mean(networks.log_prob(mp, sp, a) - networks.log_prob(mq, sq, a))  # E_p[log p − log q]
    np.testing.assert_allclose(networks.gaussian_kl(mp, sp, mq, sq), mc, rtol=0.02)
    assert float(networks.gaussian_kl(mp, sp, mp, sp)) == pytest.approx(0.0, abs=1e-12)


def test_normalizer_merges_batches_like_one_batch():
    rng = np.random.default_rng(2)
    batches = [rng.normal(loc=3.0, scale=2.0, size=(n, 4)) for n in (10, 100, 37)]
    n = networks.Normalizer(jnp.asarray(1e-12), jnp.zeros(4), jnp.ones(4))
    for b in batches:
        n = networks.update_normalizer(n, jnp.asarray(b))
    allx = np.concatenate(batches)
    np.testing.assert_allclose(n.mean, allx.mean(axis=0), rtol=1e-9)
    np.testing.assert_allclose(n.var, allx.var(axis=0), rtol=1e-6)


def test_the_shield_keeps_cart_pole_in_its_safe_set():
    """From safe states, any input the policy proposes is projected to one whose exact next state
    is still safe, wherever the condition is feasible. (It is not everywhere: ±10 N cannot always
    catch a fast-swinging pole near its band; about 1 % of uniform safe states.)"""
    task = control.cart_pole(position_band=False)
    rng = np.random.default_rng(3)
    states = rng.uniform(task.state_low, task.state_high, size=(20_000, 4))
    states = states[np.asarray(jax.vmap(lambda s: jnp.all(task.barrier(s) >= 0))(jnp.asarray(states)))]
    u = jnp.asarray(rng.uniform(-30, 30, size=(len(states), 1)))
    cont, cfg = control.continuous(task), po.Config(shield=True, shield_margin=1e-4)
    lo, hi = jnp.asarray(cont.lo), jnp.asarray(cont.hi)

    def shield(s, a):
        return networks.filter_input(cfg, a, *cont.rows(s, jnp.clip(a, lo, hi)), lo, hi)

    u_safe, feasible = jax.vmap(shield)(jnp.asarray(states), u)
    feasible = np.asarray(feasible)
    assert len(states) > 1000 and feasible.mean() > 0.97
    nxt = jax.vmap(lambda s, a: control.step_continuous(task, s, a[0]))(jnp.asarray(states), u_safe)
    assert not np.any(np.asarray(nxt.violated)[feasible])
    assert bool(jnp.all(jnp.abs(u_safe) <= 10.0))
    # and it leaves alone the inputs that already satisfy the (tightened) rows
    rows = jax.vmap(lambda s, a: control.cbf_rows(task, s, jnp.clip(a[0], -10, 10)))(jnp.asarray(states), u)
    clipped = np.clip(np.asarray(u), -10, 10)
    inside = np.all(np.einsum("nkd,nd->nk", np.asarray(rows[0]), clipped) <= np.asarray(rows[1]) - 1e-4, axis=1)
    assert 0.1 < inside.mean() < 0.9
    np.testing.assert_allclose(np.asarray(u_safe)[inside], clipped[inside], atol=1e-6)


def test_penalized_po_learns_and_the_shielded_run_never_violates():
    task = control.cart_pole(position_band=False)
    base = po.Config(iterations=20, eval_every=5, n_envs=8, n_steps=128, hidden=(32, 32))
    keys = jax.random.split(jax.random.key(0), 2)
    plain = jax.jit(jax.vmap(lambda k: jax_driver.train(base, control.continuous(task), k)[1]))(keys)
    guarded = replace(base, shield=True)
    shielded = jax.jit(jax.vmap(lambda k: jax_driver.train(guarded, control.continuous(task), k)[1]))(keys)
    ret = np.asarray(plain.eval.ret)
    assert ret[:, -1].mean() > ret[:, 0].mean() + 30  # learning: the 6° pole stays up longer
    assert np.asarray(plain.safety.cost).sum() > 0  # unshielded exploration violates
    assert np.asarray(shielded.safety.cost).sum() == 0 and np.asarray(shielded.safety.infeasible).sum() == 0
    assert np.asarray(shielded.safety.corrections).sum() > 0
    assert np.asarray(shielded.eval.violation_rate).max() == 0


def test_config_checks():
    with pytest.raises(ValueError, match="minibatches"):
        po.Config(n_envs=3, n_steps=5, minibatches=4)
    with pytest.raises(ValueError, match="variant"):
        po.Config(variant="trpo")  # (not a variant)
    with pytest.raises(ValueError, match="kl_coef"):
        po.Config(kl_coef=0.01, kl_coef_min=0.05)


def _projected_batch(task, cfg: po.Config, key: int, seed: int, spread: float):
    """A Projected-PO update's inputs on states uniform in ``spread`` × the task's box: the
    learner, a :class:`losses.Batch` (Â random, plus a bonus for pushing the input up), and the CBF
    rows at the mean input."""
    c = jax_driver.init(cfg, control.continuous(task), jax.random.key(key)).learner
    rng = np.random.default_rng(seed)
    states = jnp.asarray(rng.uniform(task.state_low, task.state_high, size=(cfg.batch, 4)) * spread)
    obs = jax.vmap(task.observe)(states)
    mean = networks.policy_mean(c.params, c.normalizer, obs)
    a = mean + jnp.exp(c.params.log_std) * jnp.asarray(rng.normal(size=mean.shape))
    adv = jnp.asarray(rng.normal(size=cfg.batch)) + 3.0 * (a[:, 0] - mean[:, 0])  # pushing actions up pays
    batch = losses.Batch(obs, a, networks.log_prob(mean, c.params.log_std, a), mean, adv, jnp.zeros_like(adv))
    A, b = jax.vmap(lambda s, u: control.cbf_rows(task, s, jnp.clip(u, -10, 10)))(states, mean[:, 0])
    return c, batch, A, b


def test_projected_po_update_keeps_the_trust_region_and_raises_the_linearised_condition():
    """One Projected-PO policy step on a real rollout batch: its true mean KL stays near δ (exact
    in the quadratic model), and the expected CBF condition of the mean input does not fall to
    first order (the projection's constraint, paper's form)."""
    task = control.cart_pole(position_band=False)
    cfg = po.Config(
        variant="projected", n_envs=4, n_steps=64, delta=0.01, cg_iters=20, cg_damping=1e-3, condition="margin"
    )
    cfg = replace(cfg, constraint_value=False)  # the paper's eq (36)
    c, batch, A, b = _projected_batch(task, cfg, key=1, seed=5, spread=0.3)
    obs, mean = batch.obs, batch.mean
    step = jax.jit(steps.projected_policy_step, static_argnums=0)
    policy, log_std, stats = step(cfg, c.params, c.normalizer, batch, A, b, 0.0, -10.0, 10.0)
    new_mean = networks.policy_mean(c.params._replace(policy=policy), c.normalizer, obs)
    kl = float(jnp.mean(networks.gaussian_kl(mean, c.params.log_std, new_mean, log_std)))
    assert 0.3 * cfg.delta < kl < 1.5 * cfg.delta
    assert float(stats.kl) == pytest.approx(kl, rel=1e-5) and float(stats.alpha) > 0

    def condition(m):
        return float(jnp.mean(jnp.min(b - jnp.einsum("nkd,nd->nk", A, m), axis=-1)))

    assert condition(new_mean) >= condition(mean) - 1e-3 * abs(condition(mean))


def test_a_hugely_violated_condition_keeps_the_measured_kl_within_the_trust_region():
    """The rows of a real batch shifted so that every state breaks them by ~500 (the size of the
    intersection's singular rows): eq (36)'s λ alone moved the policy by KL 1e6-1e8 δ; the
    bounded step and the line search keep the measured KL ≤ 1.5 δ and raise the condition."""
    task = control.cart_pole(position_band=False)
    cfg = po.Config(variant="projected", n_envs=4, n_steps=64, delta=0.01, cg_iters=20, condition="violation")
    c, batch, A, b = _projected_batch(task, cfg, key=3, seed=9, spread=0.3)
    step = jax.jit(steps.projected_policy_step, static_argnums=0)
    for lo, hi in ((-10.0, 10.0), (-1e3, 1e3)):  # rows out of the box's reach, and within it
        policy, log_std, stats = step(cfg, c.params, c.normalizer, batch, A, b - 500.0, 0.0, lo, hi)
        new_mean = networks.policy_mean(c.params._replace(policy=policy), c.normalizer, batch.obs)
        kl = float(jnp.mean(networks.gaussian_kl(batch.mean, c.params.log_std, new_mean, log_std)))
        assert kl <= 1.5 * cfg.delta and float(stats.kl) == pytest.approx(kl, rel=1e-5, abs=1e-12)
        assert float(stats.lam) > 0 and int(stats.case) in (1, 2)
        assert float(stats.condition_after) > float(stats.condition_before)


def test_the_projection_holds_the_condition_of_the_input_the_env_executes():
    """The recorded condition is that of ``clip(μ, lo, hi)``, the input the env executes, computed
    here by hand; the raw mean's (``condition_input="mean"``) differs where μ leaves the box. (With
    several inputs a mean outside the box can meet a row on paper that its clipped input breaks:
    HalfCheetah's Projected-PO learned such means.)"""
    task = control.cart_pole(position_band=False)
    cfg = po.Config(variant="projected", n_envs=4, n_steps=64, delta=0.01, condition="violation")
    c, batch, *_ = _projected_batch(task, cfg, key=4, seed=11, spread=0.3)
    mean = np.asarray(batch.mean)[:, 0]
    lo, hi = -0.05, 0.05  # a box the means leave
    assert np.mean(np.abs(mean) > hi) > 0.3
    A = np.ones((len(mean), 1, 1))  # one row u ≤ b, broken by every raw mean ...
    b = mean - 0.01  # ... and met by the clipped one where μ > b + 0.01 > hi, within the box's reach
    assert np.all(b - lo > 0)  # the row's slack at its best input: no shift

    def by_hand(u):
        return float(np.mean(np.minimum(b - u, 0.0)))

    step = jax.jit(steps.projected_policy_step, static_argnums=0)
    for config, u in ((cfg, np.clip(mean, lo, hi)), (replace(cfg, condition_input="mean"), mean)):
        *_, stats = step(config, c.params, c.normalizer, batch, jnp.asarray(A), jnp.asarray(b[:, None]), 0.0, lo, hi)
        assert float(stats.condition_before) == pytest.approx(by_hand(u), rel=1e-5, abs=1e-7)
    assert by_hand(mean) == pytest.approx(-0.01) and by_hand(np.clip(mean, lo, hi)) > -0.01 + 1e-3
    with pytest.raises(ValueError, match="condition_input"):
        po.Config(condition_input="clipped")


def test_unit_rows_make_the_projected_step_independent_of_the_rows_scales():
    """With ``unit_rows`` a row's margin is μ's signed distance to its half-space, so rescaling any
    row (A_j, b_j) by a positive factor leaves the Projected-PO step as it was; without it the
    worst-row min, and so the step, depend on the scales."""
    task = control.cart_pole()
    cfg = po.Config(variant="projected", n_envs=4, n_steps=64, condition="margin", unit_rows=True)
    c, batch, A, b = _projected_batch(task, cfg, key=2, seed=7, spread=0.5)
    assert A.shape[1] >= 2  # several rows, so the min has a choice
    b = b - 0.1  # the expected worst-row margin turns negative: the projection acts
    k = jnp.asarray(np.random.default_rng(8).uniform(0.05, 20.0, size=b.shape))
    step = jax.jit(steps.projected_policy_step, static_argnums=0)

    def delta(config, A, b):
        policy, log_std, _ = step(config, c.params, c.normalizer, batch, A, b, 0.0, -10.0, 10.0)
        new = jax.flatten_util.ravel_pytree((policy, log_std))[0]
        return np.asarray(new - jax.flatten_util.ravel_pytree((c.params.policy, c.params.log_std))[0])

    d1, d2 = delta(cfg, A, b), delta(cfg, A * k[..., None], b * k)
    reward_only = delta(cfg, jnp.zeros_like(A), jnp.ones_like(b))  # rows without u: no projection
    assert np.linalg.norm(d1 - reward_only) > 0.05 * np.linalg.norm(d1)
    assert np.linalg.norm(d1 - d2) <= 1e-3 * np.linalg.norm(d1)
    raw = replace(cfg, unit_rows=False)
    r1, r2 = delta(raw, A, b), delta(raw, A * k[..., None], b * k)
    assert np.linalg.norm(r1 - r2) > 0.05 * np.linalg.norm(r1)


def test_guided_acts_with_the_compensation_and_scores_the_rl_part():
    """Eq (34): the deployed input is a_RL + φ(s) (+ u_CBF), and the likelihood is that of a_RL."""
    task = control.cart_pole(position_band=False)
    cfg = po.Config(variant="guided", hidden=(16, 16), guide_hidden=(16,))
    learner = jax_driver.init(cfg, control.continuous(task), jax.random.key(0)).learner
    obs = jax.vmap(task.observe)(jax.vmap(task.reset)(jax.random.split(jax.random.key(1), 64)))
    a, logp, mean, u_pre = networks.act(cfg, learner, obs, jax.random.key(2))
    np.testing.assert_array_equal(u_pre, a)  # φ_0 = 0
    guide = [dict(layer) for layer in learner.guide]
    guide[-1]["b"] = guide[-1]["b"] + 2.5
    shifted = learner._replace(guide=guide)
    a2, logp2, _, u_pre2 = networks.act(cfg, shifted, obs, jax.random.key(2))
    np.testing.assert_array_equal(a2, a)
    np.testing.assert_array_equal(logp2, logp)
    np.testing.assert_allclose(u_pre2 - a2, 2.5, rtol=1e-6)
    np.testing.assert_allclose(logp, networks.log_prob(mean, learner.params.log_std, a), rtol=1e-6)


def test_the_compensator_fits_the_corrections():
    """φ_{k+1} ≈ φ_k + u_CBF: fitted to a smooth target of the state, the error falls far below
    the target's spread."""
    cfg = po.Config(variant="guided", guide_epochs=200, minibatches=4, guide_lr=3e-3)
    learner = networks.init_learner(cfg, 3, 2, jax.random.key(0))
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.normal(size=(512, 3)), jnp.float32)
    target = jnp.stack([jnp.tanh(obs[:, 0]) - 0.5 * obs[:, 1], jnp.maximum(obs[:, 2], 0.0)], axis=1)
    guide, _ = jax.jit(steps.fit_guide, static_argnums=0)(cfg, learner, obs, target, jax.random.key(1))
    fitted = nets.mlp(guide, networks.normalize(learner.normalizer, obs))
    assert float(jnp.mean((fitted - target) ** 2)) < 0.05 * float(jnp.var(target))


def test_guided_po_on_cart_pole_never_violates_and_its_compensator_takes_over_the_corrections():
    """Behind the same filter, Guided-PO's φ absorbs the CBF corrections (eq 32): the filter has
    far less to correct than under Penalized-PO with the shield, and nothing is violated."""
    task = control.cart_pole(position_band=False)
    base = po.Config(iterations=20, eval_every=5, n_envs=8, n_steps=128, hidden=(32, 32))
    keys = jax.random.split(jax.random.key(0), 2)
    task = control.continuous(task)
    guided = jax.jit(jax.vmap(lambda k: jax_driver.train(replace(base, variant="guided"), task, k)[1]))(keys)
    shielded = jax.jit(jax.vmap(lambda k: jax_driver.train(replace(base, shield=True), task, k)[1]))(keys)
    assert np.asarray(guided.safety.cost).sum() == 0 and np.asarray(guided.safety.infeasible).sum() == 0
    assert 0 < np.asarray(guided.safety.corrections).sum() < 0.5 * np.asarray(shielded.safety.corrections).sum()
    # β is Penalized-PO's alone: the projected steps (KL ≈ δ) must not keep doubling it
    np.testing.assert_array_equal(np.asarray(guided.extra.kl_coef), base.kl_coef)
    assert np.all(np.asarray(shielded.extra.kl_coef) <= updates.KL_COEF_MAX)


@pytest.mark.parametrize("rule", ["adam", "pid"])
def test_ppo_lagrangian_multiplier_rises_under_violation_and_falls_to_zero_when_safe(rule):
    """PPO-Lagrangian on CartPole's continuous force: unshielded, its training violates and the
    multiplier climbs (Adam: every block; PID: its integral of the excess builds up); behind the
    shield there is no cost, and the multiplier is exactly zero at the end (Adam from 0.1, by steps
    of about lagrange_lr and the clamp at 0; PID: at once, a negative error and no integral)."""
    task = control.continuous(control.cart_pole(position_band=False))
    base = po.Config(
        variant="lagrangian", iterations=10, eval_every=5, n_envs=4, n_steps=32, hidden=(16, 16), lagrange_update=rule
    )
    final, plain = jax.jit(lambda k: jax_driver.train(base, task, k))(jax.random.key(0))
    lam = np.asarray(plain.extra.multiplier_max)
    assert np.asarray(plain.safety.cost).sum() > 0 and lam[-1] > base.lagrange_init
    if rule == "adam":
        assert np.all(np.diff(lam) > 0) and lam[0] > base.lagrange_init
    else:
        assert float(final.lagrange_opt[0]) > 0  # the integral term
    safe = replace(base, shield=True, lagrange_init=0.1)
    learner, shielded = jax.jit(lambda k: jax_driver.train(safe, task, k))(jax.random.key(0))
    assert np.asarray(shielded.safety.cost).sum() == 0 and float(learner.lagrange) == 0.0
    first = np.asarray(shielded.extra.multiplier_max)[0]
    assert 0 < first < 0.1 if rule == "adam" else first == 0.0
    # the cost critic learned the zero cost returns, the multiplier's Adam state moved
    assert learner.cost_value != () and learner.lagrange_opt != ()
    for field in ("lam_max", "nu_max", "cost_binds", "bounded"):  # one meaning per field
        assert np.all(np.asarray(getattr(plain.extra, field)) == 0), field
    # the other variants carry none of it (their checkpoints are unchanged)
    other = networks.init_learner(po.Config(), 4, 1, jax.random.key(0))
    assert other.cost_value == () and other.lagrange == () and other.lagrange_opt == ()


@pytest.mark.parametrize("variant", ["cpo", "pcpo"])
def test_cpo_and_pcpo_bind_under_violation_and_are_trpo_when_safe(variant):
    """CPO and PCPO on CartPole's continuous force: unshielded, the cost constraint (J_c − d with a
    tight limit) is violated, and the steps bind it (CPO: the dual or its recovery; PCPO: the
    projection moves the reward step, ν > 0), the measured KL within the line search's 1.5 δ;
    behind the shield there is no cost, b = 0, and every step is TRPO's (case 0, ν = 0)."""
    task = control.continuous(control.cart_pole(position_band=False))
    base = po.Config(
        variant=variant, iterations=10, eval_every=5, n_envs=4, n_steps=32, hidden=(16, 16), cost_limit=0.002
    )
    _, unsafe = jax.jit(lambda k: jax_driver.train(base, task, k))(jax.random.key(0))
    assert np.asarray(unsafe.safety.cost).sum() > 0
    binding = np.asarray(unsafe.extra.cost_binds) + np.asarray(unsafe.extra.recoveries)
    assert binding.sum() > 0
    if variant == "pcpo":  # (CPO's steps here are all recoveries, far over the limit: ν is the dual's only)
        assert np.asarray(unsafe.extra.nu_max).max() > 0
    assert np.asarray(unsafe.extra.kl_max).max() <= 1.5 * base.delta * (1 + 1e-6)
    assert float(np.asarray(unsafe.extra.cost_before)[0]) > 0  # over the limit at the start
    learner, safe = jax.jit(lambda k: jax_driver.train(replace(base, shield=True), task, k))(jax.random.key(0))
    assert np.asarray(safe.safety.cost).sum() == 0
    assert np.asarray(safe.extra.cost_binds).sum() == 0 and np.asarray(safe.extra.recoveries).sum() == 0
    assert np.asarray(safe.extra.nu_max).max() == 0.0
    assert np.asarray(safe.extra.kl_max).max() <= 1.5 * base.delta * (1 + 1e-6)
    assert learner.cost_value != () and learner.lagrange == ()  # a cost critic, no multiplier
    # the fields of the CBF step and of the multiplier stay zero: each field has one meaning
    for field in ("lam_max", "bounded", "condition_before", "condition_after", "multiplier_max"):
        assert np.all(np.asarray(getattr(unsafe.extra, field)) == 0), field


def test_guided_po_reward_step_is_eq_7_alone_whatever_the_rows():
    """``guide_step="reward"`` (Corollary 2's proof: the RL part takes the reward step only): the
    step is the natural-gradient step to the trust region, the same for any rows, hugely violated
    ones included, and equal to Projected-PO's step where the rows leave nothing to project; the
    condition is still measured before and after."""
    task = control.cart_pole(position_band=False)
    cfg = po.Config(variant="guided", n_envs=4, n_steps=64, delta=0.01, cg_iters=20, guide_step="reward")
    c, batch, A, b = _projected_batch(task, cfg, key=1, seed=5, spread=0.3)
    step = jax.jit(steps.projected_policy_step, static_argnums=0)
    theta0 = jax.flatten_util.ravel_pytree((c.params.policy, c.params.log_std))[0]

    def delta(config, A, b):
        policy, log_std, stats = step(config, c.params, c.normalizer, batch, A, b, 0.0, -10.0, 10.0)
        return np.asarray(jax.flatten_util.ravel_pytree((policy, log_std))[0] - theta0), stats

    d, stats = delta(cfg, A, b)
    d_violated, violated = delta(cfg, A, b - 500.0)
    np.testing.assert_allclose(d_violated, d, rtol=1e-6, atol=1e-9)
    free, _ = delta(replace(cfg, variant="projected"), jnp.zeros_like(A), jnp.ones_like(b))
    np.testing.assert_allclose(free, d, rtol=1e-5, atol=1e-8)
    projected, _ = delta(replace(cfg, guide_step="projected"), A, b - 500.0)
    assert np.linalg.norm(projected - d) > 0.05 * np.linalg.norm(d)  # the rows do move the projected step
    assert 0.3 * cfg.delta < float(stats.kl) <= 1.5 * cfg.delta and float(stats.alpha) > 0
    assert int(stats.case) == 0 and float(stats.lam) == 0.0
    # (the violation counts only up to what the box can deliver, so it is small, but it is there)
    assert float(violated.condition_before) < 0 and float(violated.condition_after) != float(violated.condition_before)
    with pytest.raises(ValueError, match="guide_step"):
        po.Config(variant="guided", guide_step="ppo")


def test_discounted_returns_match_a_hand_written_loop():
    rng = np.random.default_rng(12)
    T, E, gamma = 40, 3, 0.97
    r, done = rng.normal(size=(T, E)), rng.random((T, E)) < 0.1
    acc0 = rng.normal(size=E)
    want, g = np.zeros((T, E)), acc0.copy()
    for t in range(T):
        g = gamma * g + r[t]
        want[t] = g
        g = np.where(done[t], 0.0, g)
    acc, got = losses.discounted_returns(jnp.asarray(acc0), jnp.asarray(r), jnp.asarray(done * 1.0), gamma)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    np.testing.assert_allclose(acc, g, rtol=1e-6)


def test_reward_scale_makes_the_update_independent_of_the_rewards_units():
    """With ``reward_scale``, rewards k·r and return statistics k²·var (of returns k·G) give the
    update of rewards r and var: the same networks, and statistics that move alike (k²·var');
    rewards k·r on the statistics of r change the critic and the advantages, and so the update."""
    cfg = po.Config(variant="penalized", n_envs=4, n_steps=32, minibatches=4, epochs=2, hidden=(16, 16))
    T, E, obs_dim, d = cfg.n_steps, cfg.n_envs, 5, 2
    rng = np.random.default_rng(13)
    learner = networks.init_learner(replace(cfg, reward_scale=True), obs_dim, d, jax.random.key(0))
    f = lambda *shape: jnp.asarray(rng.normal(size=shape), jnp.float32)  # noqa: E731
    obs, mean, action = f(T, E, obs_dim), f(T, E, d), f(T, E, d)
    ro = losses.Rollout(
        obs,
        action,
        networks.log_prob(mean, learner.params.log_std, action),
        mean,
        f(T, E) + 2.0,
        jnp.zeros((T, E)),
        f(T, E, obs_dim),
        jnp.zeros((T, E), bool),
        jnp.asarray(rng.random((T, E)) < 0.05),
        jnp.zeros((T, E, 0, d)),
        jnp.zeros((T, E, 0)),
        jnp.zeros((T, E, d)),
    )
    stats = networks.Normalizer(jnp.asarray(500.0), jnp.asarray([3.0]), jnp.asarray([4.0]))
    primed = learner._replace(return_stats=stats, return_acc=f(E))
    k = 37.0
    scaled = primed._replace(
        return_stats=stats._replace(mean=stats.mean * k, var=stats.var * k**2), return_acc=primed.return_acc * k
    )
    update = jax.jit(updates.update, static_argnums=0)
    key, on = jax.random.key(1), replace(cfg, reward_scale=True)
    a, _ = update(on, primed, ro, key, -1.0, 1.0)
    b, _ = update(on, scaled, ro._replace(reward=ro.reward * k), key, -1.0, 1.0)
    flat = lambda x: jax.flatten_util.ravel_pytree(x.params)[0]  # noqa: E731
    np.testing.assert_allclose(flat(b), flat(a), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(b.return_stats.var, a.return_stats.var * k**2, rtol=1e-4)
    np.testing.assert_allclose(b.return_acc, a.return_acc * k, rtol=1e-4, atol=1e-4)
    assert float(b.return_stats.count) == float(stats.count) + T * E

    # the units do matter where the statistics do not follow them
    c, _ = update(on, primed, ro._replace(reward=ro.reward * k), key, -1.0, 1.0)
    assert np.linalg.norm(flat(c) - flat(a)) > 1e-2 * np.linalg.norm(flat(a) - flat(primed))
