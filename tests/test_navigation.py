"""Navigation filter: its covariance against the Riccati solution, its actual error covariance against the same
(Monte Carlo on its own model), its gain over the raw fix, the heading across pi, the known acceleration input,
no sensor noise, and batch against single."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import navigation as nav
from auvjax.programs import cached_jit
from auvjax.dynamics import cos_sin, rotate_T, ssa
from auvjax.sensors import SensorConfig

DT = 0.1
REALISTIC = SensorConfig(sensor_noise=True, eta_white=(0.05, 0.05, 0.01), nu_white=(0.01, 0.01, 0.002))
NAV = nav.NavigationConfig(navigation="kalman", nav_accel_std=(1.0, 1.0, 0.5))


@functools.partial(cached_jit, static_argnums=(5,))  # (wrap) loaded in a later run: traces nothing
def _filter(eta_m, nu_m, sensors_cfg, nav_cfg, accel=None, wrap=False):
    """The filter over measurement sequences (K, 3, *batch): its states (K, ...), the first from `initial`."""
    if wrap:  # a heading sensor that reports in [-pi, pi)
        eta_m = eta_m.at[:, 2].set(ssa(eta_m[:, 2]))
    first = nav.initial(eta_m[0], nu_m[0], sensors_cfg)

    def body(state, meas):
        state = nav.step(state, meas[0], meas[1], DT, sensors_cfg, nav_cfg, accel)
        return state, state

    _, rest = jax.lax.scan(body, first, (eta_m[1:], nu_m[1:]))
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, rest)


@functools.partial(cached_jit, static_argnums=(1, 2))
def _truth(key, steps, n, q, eta0, w0):
    """A truth that moves exactly as the filter's model: white earth-frame acceleration of std q per axis
    (the discrete model p+ = p + T w + T^2/2 a, w+ = w + T a), (K, 3, n) each for eta and w."""
    acc = jnp.asarray(q, jnp.float32)[:, None] * jax.random.normal(key, (steps - 1, 3, n))

    def body(carry, a):
        p, w = carry
        nxt = (p + DT * w + 0.5 * DT * DT * a, w + DT * a)
        return nxt, nxt

    start = (jnp.broadcast_to(jnp.asarray(eta0, jnp.float32)[:, None], (3, n)),
             jnp.broadcast_to(jnp.asarray(w0, jnp.float32)[:, None], (3, n)))
    _, (p, w) = jax.lax.scan(body, start, acc)
    return jnp.concatenate([start[0][None], p]), jnp.concatenate([start[1][None], w])


@cached_jit
def _measure(key, eta, w, sensors_cfg):
    """eta_m = eta + white noise, nu_m = J(psi)^T w + white noise (body-frame DVL / gyro noise)."""
    k_eta, k_nu = jax.random.split(key)
    nu = rotate_T(*cos_sin(eta[:, 2]), jnp.moveaxis(w, 1, 0))
    nu = jnp.moveaxis(nu, 0, 1)
    std = lambda s: jnp.asarray(s, jnp.float32)[:, None]
    return (eta + std(sensors_cfg.eta_white) * jax.random.normal(k_eta, eta.shape),
            nu + std(sensors_cfg.nu_white) * jax.random.normal(k_nu, nu.shape))


def _riccati(q, r_p, r_w):
    return nav.steady_covariance(DT, q, r_p, r_w)


def test_covariance_converges_to_the_riccati_solution():
    # catches Q's cross term T^3/2 written T^2/2 (and any other slip in the predicted or posterior covariance): the
    # filter's own P, iterated in float32, must settle on the doubling solution in float64 on every axis (after 600
    # samples the iteration is within 1e-9 of it; float32 rounding leaves 7e-7)
    steps, n = 600, 1
    eta, w = _truth(jax.random.key(0), steps, n, (0.0, 0.0, 0.0), (3.0, -2.0, 0.7), (1.0, 0.5, 0.0))
    eta_m, nu_m = _measure(jax.random.key(1), eta, w, REALISTIC)
    last = jax.tree.map(lambda a: np.asarray(a[-1, :, 0], np.float64), _filter(eta_m, nu_m, REALISTIC, NAV))
    for i in range(3):
        want = _riccati(NAV.nav_accel_std[i], REALISTIC.eta_white[i] ** 2, REALISTIC.nu_white[i] ** 2)
        got = np.array([[last.P_pp[i], last.P_pw[i]], [last.P_pw[i], last.P_ww[i]]])
        np.testing.assert_allclose(got, want, rtol=1e-5, err_msg=f"axis {i}")


def _error_moments(key, n, q, eta0, w0, sensors_cfg, samples, steps=150):
    """At each of `samples`: E[e e'] per axis over n runs, e = (estimate - truth) in p and w, as (pp, pw, ww) of
    shape (3,), and the filter's own (P_pp, P_pw, P_ww) averaged over the runs."""
    k_truth, k_meas = jax.random.split(key)
    eta, w = _truth(k_truth, steps, n, q, eta0, w0)
    eta_m, nu_m = _measure(k_meas, eta, w, sensors_cfg)
    states = _filter(eta_m, nu_m, sensors_cfg, NAV.replace(nav_accel_std=q))
    out = []
    for k in samples:
        e_p = np.asarray(states.eta_hat[k] - eta[k], np.float64)
        e_w = np.asarray(states.w_hat[k] - w[k], np.float64)
        own = tuple(np.mean(np.asarray(p[k], np.float64), -1) for p in (states.P_pp, states.P_pw, states.P_ww))
        out.append(((np.mean(e_p * e_p, -1), np.mean(e_p * e_w, -1), np.mean(e_w * e_w, -1)), own))
    return out


def _assert_moments(got, want, n, what):
    """The sampling error of a second moment of n zero-mean normals: std sqrt(2/n) var for a variance and
    sqrt((var_p var_w + cov^2) / n) for the cross moment; within 4 of those (each check's false alarm < 1e-4)."""
    pp, pw, ww = got
    tol_var = 4 * np.sqrt(2 / n)
    assert abs(pp / want[0, 0] - 1) < tol_var, (what, "P_pp", pp, want[0, 0])
    assert abs(ww / want[1, 1] - 1) < tol_var, (what, "P_ww", ww, want[1, 1])
    tol_cov = 4 * np.sqrt((want[0, 0] * want[1, 1] + want[0, 1] ** 2) / n)
    assert abs(pw - want[0, 1]) < tol_cov, (what, "P_pw", pw, want[0, 1])


@pytest.mark.parametrize("case", ["planar", "heading"])
def test_error_covariance_matches_the_riccati_solution(case):
    # catches the predicted position not advanced by T w, the gain's cross terms swapped in the state update, the
    # rotated DVL variance with cos and sin swapped (the filter's P stays its own Riccati solution, its real error
    # does not), and a wrong initial covariance (seen at the start, long forgotten at the end). A truth that
    # moves exactly as the filter's model (white acceleration of std q), measured with white noise of the
    # configured std, so the filter's P is its error covariance at every sample; planar: x and y with an
    # anisotropic DVL at heading 0.6 rad (c^2 = 0.68), no heading noise (the rotation then exact); heading: psi alone
    n = 4000
    if case == "planar":
        q, eta0, w0, axes = (1.0, 0.6, 0.0), (0.0, 0.0, 0.6), (0.5, -0.3, 0.0), (0, 1)
        sensors_cfg = SensorConfig(sensor_noise=True, eta_white=(0.05, 0.08, 0.0), nu_white=(0.01, 0.03, 0.0))
    else:
        q, eta0, w0, axes = (0.0, 0.0, 0.5), (0.0, 0.0, 3.0), (0.0, 0.0, 0.1), (2,)
        sensors_cfg = SensorConfig(sensor_noise=True, eta_white=(0.0, 0.0, 0.01), nu_white=(0.0, 0.0, 0.002))
    *early, (last, _) = _error_moments(jax.random.key(7), n, q, eta0, w0, sensors_cfg, (0, 1, -1))
    c2, s2 = np.cos(0.6) ** 2, np.sin(0.6) ** 2
    su2, sv2, sr2 = (s ** 2 for s in sensors_cfg.nu_white)
    r_w = (c2 * su2 + s2 * sv2, s2 * su2 + c2 * sv2, sr2)
    for i in axes:
        riccati = _riccati(q[i], sensors_cfg.eta_white[i] ** 2, r_w[i])
        _assert_moments([m[i] for m in last], riccati, n, f"axis {i}, last sample against the Riccati P")
        for k, (moments, own) in enumerate(early):
            own = np.array([[own[0][i], own[1][i]], [own[1][i], own[2][i]]])
            _assert_moments([m[i] for m in moments], own, n, f"axis {i}, sample {k} against the filter's P")


def test_the_filter_beats_the_raw_fix():
    # catches w_m not rotated into the earth frame (the body velocity taken for the earth-frame rate): at heading 2
    # rad the estimate then drifts off the fix instead of sharpening it. At the realistic noise the steady position
    # std is about 0.007 m against the fix's 0.05 m (Riccati: a variance ratio of 0.02); asserted: below a quarter
    key = jax.random.key(3)
    eta, w = _truth(jax.random.fold_in(key, 0), 300, 256, (0.0, 0.0, 0.0), (3.0, -2.0, 2.0), (1.0, 0.5, 0.0))
    eta_m, nu_m = _measure(jax.random.fold_in(key, 1), eta, w, REALISTIC)
    states = _filter(eta_m, nu_m, REALISTIC, NAV)
    late = slice(100, None)
    mse_filter = np.mean(np.asarray(states.eta_hat[late] - eta[late]) ** 2, axis=(0, 2))
    mse_fix = np.mean(np.asarray(eta_m[late] - eta[late]) ** 2, axis=(0, 2))
    assert np.all(mse_filter < 0.25 * mse_fix), (mse_filter, mse_fix)


def test_the_heading_estimate_crosses_pi():
    # catches the heading innovation taken without ssa: a heading fix reported in [-pi, pi) jumps by 2 pi where the
    # truth crosses pi, and the estimate must not. The truth turns at 0.2 rad/s from 3.0 rad; the estimate stays
    # continuous like the plant's psi
    steps, n = 60, 64
    eta, w = _truth(jax.random.key(4), steps, n, (0.0, 0.0, 0.0), (0.0, 0.0, 3.0), (0.5, 0.0, 0.2))
    eta_m, nu_m = _measure(jax.random.key(5), eta, w, REALISTIC)
    states = _filter(eta_m, nu_m, REALISTIC, NAV, wrap=True)
    assert float(jnp.max(eta[:, 2])) > 4.0  # the truth did cross pi
    assert float(jnp.max(jnp.abs(states.eta_hat[:, 2] - eta[:, 2]))) < 0.05  # the fix's std is 0.01 rad


def test_a_known_acceleration_enters_the_prediction():
    # catches the known acceleration input dropped from the position prediction (T^2/2 u; the rate's T u kept): a
    # truth that accelerates at a constant (0.5, -0.3, 0.05) told to the filter is followed with no mean error; the
    # mistake leaves a steady position lag of about 0.25 s^2 times the acceleration (from the steady gain), 0.12 m
    steps, n = 100, 512
    accel = jnp.asarray([0.5, -0.3, 0.05], jnp.float32)[:, None]
    t = DT * jnp.arange(steps, dtype=jnp.float32)[:, None, None]
    eta = jnp.broadcast_to(0.5 * accel * t * t, (steps, 3, n))
    w = jnp.broadcast_to(accel * t, (steps, 3, n))
    eta_m, nu_m = _measure(jax.random.key(6), eta, w, REALISTIC)
    late = slice(50, None)
    per_run = np.mean(np.asarray(_filter(eta_m, nu_m, REALISTIC, NAV, accel).eta_hat[late] - eta[late]), axis=0)
    bias, stderr = np.mean(per_run, -1), np.std(per_run, -1) / np.sqrt(n)  # runs are independent, samples not
    assert np.all(np.abs(bias) < 4 * stderr), (bias, stderr)
    assert np.all(stderr < 0.002), stderr  # the test can see a lag of 0.12 m (or 0.0125 rad in heading)


def test_without_sensor_noise_the_filter_passes_the_measurement():
    # catches the filter using the configured noise levels when sensor noise is off (the measurement is then the
    # truth): it would smooth the exact measurement of the paper's circle and lag it, by 2e-4 m/s in v. At the
    # floor the estimate is the measurement up to the model's own residual over a sample (T^3 times the path's
    # jerk, 2e-5 m: about 10 float32 ulps of 20 m) and rounding
    cfg = REALISTIC.replace(sensor_noise=False)
    steps = 200
    t = DT * jnp.arange(steps, dtype=jnp.float32)
    eta = jnp.stack([20 * jnp.cos(0.1 * t), 20 * jnp.sin(0.1 * t), 0.1 * t + jnp.pi / 2])[None].transpose(2, 1, 0)
    w = jnp.stack([-2 * jnp.sin(0.1 * t), 2 * jnp.cos(0.1 * t), 0.1 + 0 * t])[None].transpose(2, 1, 0)
    nu = jnp.moveaxis(rotate_T(*cos_sin(eta[:, 2]), jnp.moveaxis(w, 1, 0)), 0, 1)
    eta_hat, nu_hat = jax.vmap(nav.estimate)(_filter(eta, nu, cfg, NAV))
    np.testing.assert_allclose(np.asarray(eta_hat), np.asarray(eta), atol=5e-5)
    np.testing.assert_allclose(np.asarray(nu_hat), np.asarray(nu), atol=2e-5)


def test_batch_and_single_agree():
    # catches a per-axis constant broadcast against the batch axis instead of the component axis (a (3,) tuple
    # used without `column`): a batch (3, N) must give each column what a single (3,) run gives it
    steps, n = 20, 5
    eta, w = _truth(jax.random.key(8), steps, n, (1.0, 1.0, 0.5), (1.0, 2.0, 0.3), (0.5, -0.2, 0.1))
    eta_m, nu_m = _measure(jax.random.key(9), eta, w, REALISTIC)
    batch = _filter(eta_m, nu_m, REALISTIC, NAV)
    for j in range(n):
        single = _filter(eta_m[..., j], nu_m[..., j], REALISTIC, NAV)
        for got, want in zip(jax.tree.leaves(batch), jax.tree.leaves(single)):
            np.testing.assert_allclose(np.asarray(got[..., j]), np.asarray(want), rtol=1e-6, atol=1e-9)
    eta_hat, nu_hat = nav.estimate(jax.tree.map(lambda a: a[-1], batch))
    assert eta_hat.shape == nu_hat.shape == (3, n)


def test_the_closed_loop_law_sees_the_filtered_state():
    """--navigation kalman: the law's eta (Measurement.eta) is the filter's estimate, closer to the truth than the raw
    fix under white sensor noise (a loop that computes the estimate but hands the law the raw fix fails), while the
    metrics keep the true error."""
    from auvjax import closed_loop as cl
    from auvjax.config import apply_updates, field_paths

    base = cl.SimConfig(horizon=30.0)
    paths = field_paths(base)
    noisy = {"sensor_noise": True, "eta_white": (0.05, 0.05, 0.01), "nu_white": (0.01, 0.01, 0.002),
             "controller": "dob"}

    def errors(navigation):
        sim = apply_updates(base, {paths[k]: v for k, v in {**noisy, "navigation": navigation}.items()})
        scen, dstate = cl.draw_scenario(jax.random.key(3), sim)
        state = cl.initial_state(sim, scen, dstate)

        @jax.jit
        def step(state, k):
            meas = cl.measure(sim, scen, state, k * sim.dt)
            err = meas.eta[:2] - state.plant.eta[:2]
            true_err = meas.e_true[:2] - (state.plant.eta[:2] - meas.eta_d[:2])
            return err, true_err, cl.advance(sim, scen, state, meas, jnp.zeros(3), jax.random.fold_in(
                jax.random.key(4), k))

        out, true_out = [], []
        for k in range(sim.num_steps):
            err, true_err, state = step(state, k)
            out.append(np.asarray(err))
            true_out.append(np.asarray(true_err))
        return np.sqrt(np.mean(np.square(out[50:]))), np.abs(true_out).max()

    raw, raw_true = errors("none")
    filtered, filtered_true = errors("kalman")
    assert raw == pytest.approx(0.05, rel=0.2)
    assert filtered < 0.5 * raw
    assert raw_true < 1e-5 and filtered_true < 1e-5
