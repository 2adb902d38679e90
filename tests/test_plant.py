"""The true plant by known answers a physicist would check: the thrust lag's step response at its time constant,
and a steady current seen in the body frame at a known heading (the vehicle drifts with it, feeling no force)."""
import math

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import disturbances as dist
from auvjax.dynamics import make_params
from auvjax.plant import PlantConfig, PlantState, plant_step

ZERO3 = (0.0, 0.0, 0.0)


def _disturbance(current=(0.0, 0.0)):
    params, state = dist.sample_disturbance(jax.random.key(0), dist.DisturbanceConfig(disturbance="none"))
    return params, state.replace(current=jnp.asarray(current, jnp.float32))


def _simulate(cfg, components, params, current, state, tau_cmd, dt, steps):
    dparams, dstate = _disturbance(current)

    def body(s, k):
        return plant_step(cfg, components, params, dparams, dstate, s, tau_cmd, k * dt, dt, 4), None

    return jax.jit(lambda s: jax.lax.scan(body, s, jnp.arange(steps, dtype=jnp.float32))[0])(state)


def test_a_first_order_thrust_lag_reaches_1_minus_1_over_e_at_its_time_constant():
    """A step in the command through a lag of time constant T = 0.5 s: the delivered thrust is F (1 - 1/e) at t = T,
    and a body of mass M without damping then moves at F T / (e M) (the integral of F (1 - exp(-t/T)) / M), not at
    F T / M. Catches a lag of the wrong time constant (divided by T written as times T: 4x too slow here, 25x at
    T = 0.2 s) and a lag whose state never reaches the body (the command acting at once)."""
    lag, force, mass = 0.5, 50.0, 100.0
    cfg = PlantConfig(thrust_lag=lag)
    params = make_params((mass, 120.0, 30.0), ZERO3, ZERO3)
    start = PlantState(jnp.zeros(3), jnp.zeros(3), jnp.zeros(3))
    end = _simulate(cfg, (), params, (0.0, 0.0), start, jnp.asarray([force, 0.0, 0.0]), dt=0.05, steps=10)
    np.testing.assert_allclose(float(end.tau[0]), force * (1 - math.exp(-1)), rtol=1e-4)
    np.testing.assert_allclose(float(end.nu[0]), force * lag / (math.e * mass), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(end.nu[1:]), 0.0, atol=1e-7)


def test_a_steady_current_at_a_known_heading():
    """A vehicle at rest, heading 30 degrees, in a steady current V = (0.3, -0.2) m/s (earth frame), no thrust:
    it is carried along until it moves with the water, so its body-frame velocity is J(30 deg)^T V (surge
    0.3 cos 30 - 0.2 sin 30 = 0.15981, sway -0.3 sin 30 - 0.2 cos 30 = -0.32321) and its position advances at V.
    Equal surge and sway masses: no Munk moment, so the heading stays. Catches the current rotated by J instead of
    J^T, and the relative velocity nu_r = nu + nu_current (the vehicle then drifts against the current)."""
    psi = math.pi / 6
    params = make_params((100.0, 100.0, 30.0), (50.0, 50.0, 20.0), (10.0, 10.0, 5.0))
    start = PlantState(jnp.asarray([0.0, 0.0, psi]), jnp.zeros(3), jnp.zeros(3))
    cfg, dt = PlantConfig(), 0.1
    settled = _simulate(cfg, ("current",), params, (0.3, -0.2), start, jnp.zeros(3), dt, 600)
    later = _simulate(cfg, ("current",), params, (0.3, -0.2), settled, jnp.zeros(3), dt, 100)
    np.testing.assert_allclose(np.asarray(settled.nu), [0.15981, -0.32321, 0.0], atol=1e-4)
    np.testing.assert_allclose(float(settled.eta[2]), psi, atol=1e-6)
    np.testing.assert_allclose(np.asarray(later.eta[:2] - settled.eta[:2]) / (100 * dt), [0.3, -0.2], atol=1e-4)


def test_the_current_seen_from_a_vehicle_heading_east():
    """A current of 0.2 m/s to the north (earth x) seen from a vehicle heading east (psi = 90 degrees) comes from
    its left: body velocity (0, -0.2, 0). Catches J in place of J^T (the current would come from the right)."""
    state = _disturbance((0.2, 0.0))[1]
    body = dist.current_body(jnp.cos(jnp.pi / 2), jnp.sin(jnp.pi / 2), ("current",), state)
    np.testing.assert_allclose(np.asarray(body), [0.0, -0.2, 0.0], atol=1e-7)
    assert dist.current_body(1.0, 0.0, (), state) is None
