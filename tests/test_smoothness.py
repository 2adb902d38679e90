"""Control quality and smoothing: rate, high-frequency power, saturation and peak metrics; the low-pass on the
compensator, the action-rate penalty in the reward and the CAPS terms of the actor loss."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import closed_loop as cl
from auvjax import env as envlib
from auvjax import metrics, rollout
from auvjax.programs import cached_jit
from auvjax.td3 import TD3Config, caps_penalty, policy_apply, td3_init, td3_update
from tests.test_td3 import ACT, OBS, _batch

DT = 0.1


@jax.jit
def _metrics_of(tau, action, cutoff):
    """Per-rollout metrics of one rollout whose applied tau (steps, 3) and action (steps, 3) are given."""
    hp = metrics.highpass(cutoff, DT)

    def body(acc, x):
        t, a = x
        return metrics.accumulate(acc, jnp.zeros(3), t, jnp.zeros(3, bool), a, True, DT, hp), None

    acc, _ = jax.lax.scan(body, metrics.accum_init(jnp.float32), (tau, action))
    return metrics.finalize(acc, DT)


def test_control_rate_total_variation_peak_and_saturation():
    n = 200
    k = np.arange(n, dtype=np.float32)
    tau = np.stack([3.0 * k, -5.0 * k, np.where(k % 2 == 0, 1.0, -1.0)], axis=1).astype(np.float32)
    action = np.zeros((n, 3), np.float32)
    action[:40, 0] = 1.0  # 40 saturated samples on x, 10 just below the threshold on y
    action[:10, 1] = 0.98
    m = jax.device_get(_metrics_of(tau, action, 2.0))
    # a ramp of 3 per sample is 30 per second; a sign flip of 2 every sample is 20 per second
    np.testing.assert_allclose(m["control_rate"], [30.0, 50.0, 20.0], rtol=1e-5)
    np.testing.assert_allclose(m["total_variation"], [3.0 * (n - 1), 5.0 * (n - 1), 2.0 * (n - 1)], rtol=1e-5)
    np.testing.assert_allclose(m["peak_tau"], [3.0 * (n - 1), 5.0 * (n - 1), 1.0])
    np.testing.assert_allclose(m["saturation_fraction"], [40 / n, 0.0, 0.0])


def test_high_frequency_fraction_separates_fast_from_slow():
    t = DT * np.arange(2000, dtype=np.float32)
    tau = np.stack([np.sin(10.0 * t), np.sin(0.2 * t), 5.0 + np.sin(10.0 * t)], axis=1).astype(np.float32)
    m = jax.device_get(_metrics_of(tau, np.zeros_like(tau), 2.0))
    hf = m["hf_fraction"]
    assert hf[0] > 0.95 and hf[1] < 0.01  # a high-pass, not a low-pass
    assert hf[2] == pytest.approx(hf[0], abs=0.02)  # against the variance: a constant offset is no power


def test_highpass_is_minus_3db_at_the_cutoff():
    b0, b1, b2, a1, a2 = (float(c) for c in metrics.highpass(2.0, DT))
    gain = lambda w: abs((b0 + b1 * np.exp(-1j * w * DT) + b2 * np.exp(-2j * w * DT))
                         / (1 + a1 * np.exp(-1j * w * DT) + a2 * np.exp(-2j * w * DT)))
    assert gain(2.0) == pytest.approx(1 / math.sqrt(2), rel=1e-5)  # prewarped: exactly at the cutoff
    assert gain(0.0) == pytest.approx(0.0, abs=1e-7) and gain(math.pi / DT) == pytest.approx(1.0, rel=1e-6)


EXACT = cl.SimConfig(horizon=3.0, steady_t0=1.0)
EXACT = EXACT.replace(plant=EXACT.plant.replace(eps_mass=0.0, eps_damp=0.0))


def _constant(meas, force):
    return jnp.broadcast_to(force, meas.nu.shape).astype(meas.nu.dtype)


def _filtered(key, force):
    """Traces of the constant compensation `force` without and with a 0.5 s low-pass."""
    return [rollout.make_rollout(EXACT.replace(comp_lowpass=tc), 1, trajectory=True, compensator=_constant,
                                 action_scale=(100.0, 100.0, 10.0))(key, force) for tc in (0.0, 0.5)]


@pytest.fixture(scope="module")
def filtered_runs():
    """`_filtered` in one program (loaded in a later run)."""
    return jax.device_get(cached_jit(_filtered)(jax.random.key(0), jnp.asarray([50.0, -100.0, 10.0])))


def test_lowpass_step_response_is_exact_in_the_rollout(filtered_runs):
    (per_raw, _, raw), (per_lp, _, lp) = filtered_runs
    force = np.asarray([50.0, -100.0, 10.0])
    np.testing.assert_allclose(raw.tau_extra[:, :, 0], np.broadcast_to(force, (30, 3)), rtol=1e-6)
    k = np.arange(1, 31)[:, None]
    np.testing.assert_allclose(lp.tau_extra[:, :, 0], force * (1 - np.exp(-k * DT / 0.5)), rtol=1e-5)
    # the applied tau is what the thrusters get: nominal plus the filtered compensation
    np.testing.assert_allclose(lp.tau[:, :, 0], lp.tau_nominal[:, :, 0] + lp.tau_extra[:, :, 0], rtol=1e-5,
                               atol=1e-3)
    # the saturation fraction reads the compensator's own action, before the filter: y is at -1 every sample
    np.testing.assert_allclose(per_lp["saturation_fraction"][:, 0], [0.0, 1.0, 1.0])
    assert per_lp["control_rate"][0, 0] != pytest.approx(per_raw["control_rate"][0, 0], rel=1e-3)


ENV = envlib.EnvConfig(sim=EXACT.replace(horizon=2.0), observation="extended")


@jax.jit
def _two_steps(cfg: envlib.EnvConfig, actions):
    obs, state = envlib.reset(jax.random.key(1), cfg)
    out = []
    for a in actions:
        obs, state, reward, *_ = envlib.step(jax.random.key(2), state, a, cfg)
        out.append((reward, state.loop.tau_extra))
    return out


def test_rate_penalty_is_the_squared_change_of_the_applied_compensation():
    actions = jnp.asarray([[0.5, -0.2, 0.1], [-0.5, 0.4, 0.1]], jnp.float32)
    plain = _two_steps(ENV, actions)
    penalised = _two_steps(ENV.replace(rate_weight=0.3), actions)
    change = np.asarray(actions[1] - actions[0])
    assert float(plain[1][0] - penalised[1][0]) == pytest.approx(0.3 * float(np.sum(change**2)), rel=1e-4)
    # the first step is a change from no compensation
    assert float(plain[0][0] - penalised[0][0]) == pytest.approx(0.3 * float(np.sum(np.asarray(actions[0])**2)),
                                                                 rel=1e-4)
    # with a low-pass the environment applies the filtered compensation, as the rollout does
    tc = 0.5
    filtered = _two_steps(ENV.replace(sim=ENV.sim.replace(comp_lowpass=tc)), actions)
    alpha = 1 - math.exp(-DT / tc)
    scale = np.asarray(ENV.action_scale)
    first = alpha * np.asarray(actions[0]) * scale
    np.testing.assert_allclose(np.asarray(filtered[0][1]), first, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(filtered[1][1]), first + alpha * (np.asarray(actions[1]) * scale - first),
                               rtol=1e-5)


def test_nominal_rate_penalty_is_the_squared_change_of_the_nominal_tau_the_step_causes():
    """Fails if the penalty reads the wrong pair of nominal taus (the same sample twice, or the one before), drops
    the action scale, forgets the square, or ignores its per-axis weights (or applies them to the wrong axis)."""
    action = jnp.asarray([0.5, -0.2, 0.1], jnp.float32)
    _, state = envlib.reset(jax.random.key(1), ENV)
    step = jax.jit(envlib.step)
    _, nxt, plain, *_ = step(jax.random.key(2), state, action, ENV)
    _, _, penalised, *_ = step(jax.random.key(2), state, action, ENV.replace(nominal_rate_weight=0.7))
    change = (np.asarray(nxt.meas.tau_nominal) - np.asarray(state.meas.tau_nominal)) / np.asarray(ENV.action_scale)
    assert np.abs(change).max() > 1e-3  # the step moves the nominal law's tau
    assert float(plain - penalised) == pytest.approx(0.7 * float(np.sum(change**2)), rel=1e-4)
    _, _, heading, *_ = step(jax.random.key(2), state, action,
                             ENV.replace(nominal_rate_weight=0.7, nominal_rate_axes=(0.0, 0.0, 2.0)))
    assert float(plain - heading) == pytest.approx(0.7 * 2.0 * float(change[2] ** 2), rel=1e-4)  # psi alone, x2


SMALL = TD3Config(actor_hidden=(16, 16), critic_hidden=(16, 16), batch_size=32, policy_delay=1)


def test_caps_penalty_matches_its_definition():
    st = cached_jit(td3_init, static_argnums=(2, 3))(jax.random.key(0), SMALL, OBS, ACT)
    batch = _batch(3)
    cfg = SMALL.replace(caps_temporal=2.0, caps_spatial=0.5, caps_sigma=0.3)
    key = jax.random.key(9)
    apply = lambda obs: policy_apply(cfg, st.actor_params, obs)
    got = float(jax.jit(lambda c: caps_penalty(c, apply, batch.obs, batch.next_obs, key))(cfg))
    a, a_next = np.asarray(apply(batch.obs)), np.asarray(apply(batch.next_obs))
    eps = np.asarray(jax.random.normal(key, batch.obs.shape))
    a_near = np.asarray(apply(batch.obs + 0.3 * eps))
    want = 2.0 * np.mean(np.sum((a - a_next) ** 2, -1)) + 0.5 * np.mean(np.sum((a - a_near) ** 2, -1))
    assert got == pytest.approx(want, rel=1e-5) and got > 0


def test_caps_terms_enter_the_actor_loss():
    update = cached_jit(td3_update)
    st = cached_jit(td3_init, static_argnums=(2, 3))(jax.random.key(0), SMALL, OBS, ACT)
    batch, key = _batch(4), jax.random.key(5)
    _, plain = update(st, batch, key, SMALL)
    cfg = SMALL.replace(caps_temporal=3.0, caps_spatial=1.0)
    new, smooth = update(st, batch, key, cfg)
    # the same critic step, then -Q1 + the penalty at the pre-update actor (key folded with 1)
    apply = lambda obs: policy_apply(cfg, st.actor_params, obs)
    penalty = float(caps_penalty(cfg, apply, batch.obs, batch.next_obs, jax.random.fold_in(key, 1)))
    assert float(smooth["critic_loss"]) == float(plain["critic_loss"])
    assert float(smooth["actor_loss"]) == pytest.approx(float(plain["actor_loss"]) + penalty, rel=1e-5)
    # training on with a big temporal weight leaves |pi(s) - pi(s')| far smaller than training on without it
    gap = lambda p: float(np.mean(np.sum((np.asarray(policy_apply(SMALL, p, batch.obs))
                                          - np.asarray(policy_apply(SMALL, p, batch.next_obs))) ** 2, -1)))
    for i in range(20):  # first a policy that varies with the observation
        st, _ = update(st, _batch(10 + i), jax.random.key(i), SMALL)
    runs = {}
    for name, c in (("plain", SMALL), ("caps", SMALL.replace(caps_temporal=100.0))):
        s = st
        for i in range(20):
            s, _ = update(s, batch, jax.random.key(50 + i), c)
        runs[name] = gap(s.actor_params)
    assert gap(st.actor_params) > 1e-4 and runs["caps"] < 0.2 * runs["plain"], runs
