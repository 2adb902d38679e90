"""Classical baselines and sensor noise: the disturbance observer converges at its bandwidth and rejects d in the
loop, the sliding-mode term has its boundary layer, sensor noise is a constant bias plus fresh white noise, the
metrics use the true error, the realistic preset and the CLI accept the new laws, and the baselines' selection
score ranks robustness first. Each test names the one-line mistake it catches."""
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import closed_loop as cl
from auvjax import observer
from auvjax.controller import ControllerConfig, Tracking, sliding_term
from auvjax.dynamics import hydro, make_params, nu_dot, rk4
from auvjax.rollout import make_rollout
from auvjax.scenarios import with_scenario
from auvjax.sensors import SensorConfig
from auvjax.stats import summarize
from auvjax.train import preset_config

D_CONST = jnp.asarray([120.0, -250.0, 8.0])


def _observer_errors(bandwidth, steps=40, dt=0.1):
    """|d_hat - d| / |d| per axis and sample for the exact model under a constant d, moving at about nu0 (tau holds
    it there against C(nu) nu + D(nu) nu and d, plus a slow small wobble)."""
    model = make_params()
    gain = observer.observer_gain(bandwidth, dt, jnp.zeros(3))
    nu0 = jnp.asarray([1.0, -0.5, 0.1])
    hold = hydro(model, nu0) - D_CONST

    def body(carry, k):
        nu, z = carry
        d_hat = observer.estimate(model, z, nu, gain, dt)
        tau = hold + jnp.asarray([10.0, 20.0, 0.5]) * jnp.sin(0.5 * k * dt)
        z = observer.update(model, z, nu, tau, gain, dt)
        f = lambda t, x: nu_dot(model, x, tau, D_CONST)
        nu = _rk(f, nu, dt)
        return (nu, z), jnp.abs(d_hat - D_CONST) / jnp.abs(D_CONST)

    _, err = jax.lax.scan(body, (nu0, observer.initial(model, nu0, gain, dt)), jnp.arange(steps))
    return np.asarray(err)


def _rk(f, nu, dt, substeps=8):
    """The exact plant over one sample: RK4 substeps with tau and d held."""
    for i in range(substeps):
        nu = rk4(f, nu, i * dt / substeps, dt / substeps)
    return nu


def test_observer_converges_to_a_constant_disturbance_at_its_bandwidth():
    """Mistakes caught: the observer gain's sign flipped (z + g ...: the estimate runs away), the Euler gain l T in
    place of 1 - exp(-l T) (converges at another rate), the model's C(nu) nu + D(nu) nu left out of the update (a
    bias while nu moves)."""
    bw = 3.0
    err = _observer_errors(bw)
    np.testing.assert_allclose(err[0], 1.0, atol=1e-6)  # starts from a zero estimate
    expected = np.exp(-bw * 1.0)  # after t = 1 s (10 samples)
    np.testing.assert_allclose(err[10], expected, atol=0.15 * expected)
    assert np.all(err[-1] < 1e-3)


def test_dob_rejects_the_paper_disturbance_in_the_loop():
    """Mistake caught: the estimate fed forward with the wrong sign (tau + d_hat doubles the disturbance)."""
    sim = cl.SimConfig(horizon=20.0, steady_t0=10.0)
    sim = sim.replace(plant=sim.plant.replace(eps_mass=0.0, eps_damp=0.0))
    out = {}
    for kind in ("nominal", "dob"):
        s = sim.replace(controller=sim.controller.replace(controller=kind, dob_bandwidth=(10.0,) * 3))
        per, div, _ = make_rollout(s, 4)(jax.random.key(900))
        out[kind] = summarize(jax.device_get(per), jax.device_get(div))
    assert out["dob"]["outcomes"]["tracked"] == 4
    for a in ("x", "y"):
        # residual of a first-order estimate of the 1 rad/s d at l = 10: |j / (j + 10)| ~ 0.1, squared 0.01
        assert out["dob"]["mse_steady_median"][a] < 0.05 * out["nominal"]["mse_steady_median"][a]


def test_sliding_term_is_linear_inside_the_boundary_layer():
    """Mistakes caught: sign(s) in place of sat(s / phi) (the boundary layer dropped), the gain's sign flipped."""
    cfg = ControllerConfig(smc_gain=(300.0, 800.0, 40.0), smc_width=(0.2, 0.4, 0.1))
    nu_c = jnp.zeros(3)
    trk = Tracking(e=jnp.zeros(3), nu_c=nu_c, nu_c_dot=jnp.zeros(3))
    inside = sliding_term(jnp.asarray([0.1, -0.1, 0.05]), trk, cfg)
    np.testing.assert_allclose(inside, [-150.0, 200.0, -20.0], rtol=1e-6)
    outside = sliding_term(jnp.asarray([1.0, -2.0, 0.5]), trk, cfg)
    np.testing.assert_allclose(outside, [-300.0, 800.0, -40.0], rtol=1e-6)


def test_smc_does_not_chatter_in_the_loop():
    """Mistake caught: the boundary layer dropped in the loop (sign(s): the thrust switches by 2K every sample, a
    control rate far above the nominal law's)."""
    sim = cl.SimConfig(horizon=20.0, steady_t0=10.0)
    rates = {}
    for kind in ("nominal", "smc"):
        per, div, _ = make_rollout(sim.replace(controller=sim.controller.replace(controller=kind)), 4)(
            jax.random.key(901))
        s = summarize(jax.device_get(per), jax.device_get(div))
        rates[kind] = np.asarray([s["control_rate"][a] for a in ("x", "y", "psi")])
    assert np.all(rates["smc"] < 3.0 * rates["nominal"] + 50.0), rates


def test_sensor_noise_is_a_constant_bias_plus_fresh_white_noise():
    """Mistakes caught: the bias redrawn every sample (it would average out), the white noise not redrawn (a second
    bias), the noise added to the plant instead of the measurement (the plant would drift)."""
    sensors = SensorConfig(sensor_noise=True, eta_white=(0.05, 0.1, 0.01), eta_bias=(0.3, 0.3, 0.02),
                           nu_white=(0.01, 0.02, 0.003), nu_bias=(0.01, 0.01, 0.001))
    sim = cl.SimConfig(sensors=sensors, horizon=40.0)
    scen, dstate = cl.draw_scenario(jax.random.key(902), sim)
    state = cl.initial_state(sim, scen, dstate)

    def body(state, k):
        meas = cl.measure(sim, scen, state, k * sim.dt)
        diff = jnp.stack([meas.eta - state.plant.eta, meas.nu - state.plant.nu])
        return cl.advance(sim, scen, state, meas, jnp.zeros(3), jax.random.fold_in(jax.random.key(7), k)), diff

    _, diff = jax.lax.scan(body, state, jnp.arange(400))
    diff = np.asarray(diff[1:])  # the first measurement has no white noise yet
    np.testing.assert_allclose(diff.mean(0), np.asarray(scen.sensor_bias), atol=0.25 * 0.1)
    std = diff.std(0)
    white = np.asarray([sensors.eta_white, sensors.nu_white])
    np.testing.assert_allclose(std, white, rtol=0.2)


def test_metrics_use_the_true_error_under_a_position_bias():
    """Mistake caught: the metrics accumulate the measured error (the law drives it to 0, hiding the offset b)."""
    sensors = SensorConfig(sensor_noise=True, eta_bias=(0.3, 0.0, 0.0))
    sim = cl.SimConfig(sensors=sensors, horizon=20.0, steady_t0=10.0,
                       disturbance=cl.DisturbanceConfig(disturbance="none"))
    sim = sim.replace(plant=sim.plant.replace(eps_mass=0.0, eps_damp=0.0))
    per, _, _ = make_rollout(sim, 64)(jax.random.key(903))
    mse_x = np.asarray(per["mse_steady"])[0]
    assert 0.5 * 0.09 < mse_x.mean() < 1.6 * 0.09  # E[b^2] = 0.3^2


@pytest.mark.slow
def test_realistic_preset_and_the_rollout_cli_accept_the_new_laws(tmp_path):
    """Mistakes caught: the realistic preset not switching sensor noise on, `dob` missing from --controller, the
    rollout CLI ignoring --scenario."""
    cfg = preset_config("realistic")
    assert cfg.env.sim.sensors.sensor_noise and cfg.env.sim.plant.thrust_lag > 0
    assert with_scenario(cl.SimConfig(), "realistic").sensors.eta_white == cfg.env.sim.sensors.eta_white
    cmd = [sys.executable, "-m", "auvjax.rollout", "--controller", "dob", "--scenario", "realistic", "--eta-white",
           "0.05,0.05,0.01", "--num-rollouts", "2", "--horizon", "2", "--devices", "1", "--out", str(tmp_path / "r")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    written = json.loads((tmp_path / "r" / "metrics.json").read_text())["config"]
    assert written["sensors"]["sensor_noise"] and written["plant"]["thrust_lag"] == 0.2
    bad = subprocess.run(cmd[:4] + ["magic"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "--controller" in bad.stderr


def test_selection_score_ranks_robustness_before_mse():
    """Mistake caught: the score comparing the MSE first (a law that loses its heading on some scenarios but has a
    lower median would be chosen)."""
    sys.path.insert(0, "experiments")
    from baselines import score

    med = lambda v: {"x": v, "y": v, "psi": v}
    robust = {"mse_median": med(1e-2), "outcomes": {"tracked": 10, "heading_lost": 0, "diverged": 0}}
    fragile = {"mse_median": med(1e-4), "outcomes": {"tracked": 9, "heading_lost": 1, "diverged": 0}}
    assert score(robust) < score(fragile)
    np.testing.assert_allclose(score(robust)[1], 1e-2, rtol=1e-9)
