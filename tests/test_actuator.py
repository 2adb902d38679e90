"""The law's thrust-lag model and its lead inversion (auvjax/actuator.py) against the plant's lag."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import actuator
from auvjax import closed_loop as cl
from auvjax.closed_loop import SimConfig
from auvjax.config import apply_updates, field_paths
from auvjax.plant import PlantState, plant_step
from auvjax.rollout import make_rollout


def sim_with(**values) -> SimConfig:
    """SimConfig() with fields set by name."""
    base = SimConfig(horizon=60.0)
    paths = field_paths(base)
    return apply_updates(base, {paths[k]: v for k, v in values.items()})


def test_lag_model_is_the_plants_lag_over_a_sample():
    """tau_hat after one held sample and its sample mean equal the plant's integrated lag (fine RK4 substeps) — a
    mistake in a = exp(-T_s / T) or phi = (T / T_s)(1 - a) moves them by tens of percent."""
    sim = sim_with(thrust_lag=0.2, disturbance="none")
    scen, dstate = cl.draw_scenario(jax.random.key(0), sim)
    u = jnp.asarray([100.0, -300.0, 20.0])
    start = PlantState(jnp.zeros(3), jnp.zeros(3), jnp.asarray([50.0, 50.0, -5.0]))
    dt, n = 0.1, 200
    slice_step = jax.jit(lambda state: plant_step(sim.plant, sim.disturbance.components, scen.plant, scen.disturbance,
                                                  dstate, state, u, 0.0, dt / n, 1))
    taus = [start.tau]
    state = start
    for _ in range(n):  # the plant's own lag over the sample, in n slices, its mean by the trapezoid rule
        state = slice_step(state)
        taus.append(state.tau)
    mean = (jnp.sum(jnp.stack(taus), axis=0) - 0.5 * (taus[0] + taus[-1])) / n
    model, tau_mean = actuator.advance(actuator.initial(u).replace(tau_hat=start.tau), u, (0.2,) * 3, dt)
    np.testing.assert_allclose(model.tau_hat, taus[-1], rtol=1e-5)
    np.testing.assert_allclose(tau_mean, mean, rtol=1e-4)


def test_no_lag_model_passes_the_command_through():
    """T_hat = 0: the model delivers the command at once, and its mean is the command (no division by zero)."""
    u = jnp.asarray([1.0, 2.0, 3.0])
    model, tau_mean = actuator.advance(actuator.initial(u), u, (0.0,) * 3, 0.1)
    np.testing.assert_array_equal(model.tau_hat, u)
    np.testing.assert_array_equal(tau_mean, u)


def test_lead_rate_is_the_filtered_backward_difference():
    """A ramp tau_k = c k T_s: the raw rate is c from the second sample; the first is tau_0 / T_s (the thrusters start
    at rest); with a filter the first rate is (1 - b) tau_0 / T_s and the rate tends to c."""
    dt, c = 0.1, 50.0
    for filt in (0.0, 0.3):
        state = actuator.initial(jnp.zeros(3))
        rates = []
        for k in range(60):
            tau = jnp.full(3, c * dt * (k + 1))
            _, state = actuator.lead(state, tau, (0.2,) * 3, (filt,) * 3, dt)
            rates.append(float(state.tau_dot[0]))
        b = np.exp(-dt / filt) if filt else 0.0
        assert rates[0] == pytest.approx((1 - b) * c * dt / dt, rel=1e-5)
        assert rates[-1] == pytest.approx(c, rel=1e-3)
        if not filt:
            assert rates[1] == pytest.approx(c, rel=1e-5)
    cmd, _ = actuator.lead(actuator.initial(jnp.zeros(3)), jnp.ones(3), (0.2,) * 3, (0.0,) * 3, dt)
    np.testing.assert_allclose(cmd, 1.0 + 0.2 * 1.0 / dt, rtol=1e-6)  # u = tau + T_hat tau_dot, the sign


def eta_of(**values):
    """The pose trajectory (steps, 3) of one rollout under the paper's disturbance on the exact model."""
    _, _, tr = make_rollout(sim_with(eps_mass=0.0, eps_damp=0.0, **values), 1, trajectory=True)(jax.random.key(0))
    return np.asarray(tr.eta)[:, :, 0]


@pytest.mark.parametrize("law", ["nominal", "dob"])
def test_lead_recovers_the_lag_free_trajectory(law):
    """With the exact lag model (T_hat = T = 0.2 s) and no noise, the lead law's trajectory stays within 3 cm / 0.03 rad
    of the lag-free law's over 60 s, where the lag alone moves it by more than 20 cm (a flipped lead, a lead on the
    wrong time constant, or a first command that does not lead the first step all leave >= 0.1 m)."""
    free = eta_of(controller=law)
    lagged = np.abs(eta_of(controller=law, thrust_lag=0.2) - free).max(axis=0)
    lead = np.abs(eta_of(controller=law, thrust_lag=0.2, actuator="lead") - free).max(axis=0)
    assert lagged[:2].min() > 0.2
    assert lead.max() < 0.03, lead


def test_observer_sees_the_delivered_thrust():
    """No disturbance, exact model and lag model: the lag is the only lumped disturbance; the observer of the lead
    law, fed the model's delivered thrust, estimates nearly none of it after the first command's step has settled
    (2 s), where the command-fed observer sees hundreds of newtons (an observer fed the lead command instead of the
    model's thrust sees the lead term as a disturbance)."""
    def d_hat_peak(actuator_kind):
        sim = sim_with(controller="dob", eps_mass=0.0, eps_damp=0.0, paper_gain=0.0, thrust_lag=0.2,
                       actuator=actuator_kind, dob_bandwidth=(10.0,) * 3, horizon=20.0)
        scen, dstate = cl.draw_scenario(jax.random.key(0), sim)
        state = cl.initial_state(sim, scen, dstate)

        @jax.jit
        def step(state, k):
            meas = cl.measure(sim, scen, state, k * sim.dt)
            return meas.d_hat, cl.advance(sim, scen, state, meas, jnp.zeros(3), jax.random.key(0))

        peak = np.zeros(3)
        for k in range(sim.num_steps):
            d_hat, state = step(state, k)
            if k * sim.dt >= 2.0:
                peak = np.maximum(peak, np.abs(np.asarray(d_hat)))
        return peak

    seen_by_command, seen_by_model = d_hat_peak("none"), d_hat_peak("lead")
    assert seen_by_command.min() > 100.0
    assert (seen_by_model < 0.01 * seen_by_command).all(), (seen_by_model, seen_by_command)


def test_lag_and_filter_flags_without_their_switch_are_ignored_fields():
    """--lead-filter needs the lead, --lag-hat the lead or the thrust estimate, --nav-accel-std the Kalman filter: each
    is listed as having no effect without its switch (the CLIs refuse it in one line), and not with it."""
    from auvjax.rollout import ignored_fields

    plain = ignored_fields(sim_with())
    assert {"lead_filter", "lag_hat", "nav_accel_std"} <= set(plain)
    assert "lag_hat" not in ignored_fields(sim_with(estimate_actuator=True))
    lead = ignored_fields(sim_with(actuator="lead", navigation="kalman"))
    assert not {"lead_filter", "lag_hat", "nav_accel_std"} & set(lead)
