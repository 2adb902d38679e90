"""Controller: nu_c_dot is the exact rate of nu_c along the motion; exact-model convergence; oracle and none."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import closed_loop as cl
from auvjax import rollout
from auvjax.controller import ControllerConfig, tracking_error, virtual_control
from auvjax.dynamics import J, ssa
from auvjax.programs import cached_jit
from auvjax.stats import summarize
from auvjax.references import FAMILIES, ReferenceConfig, reference

# non-unit gains, so a dropped gain cannot hide
GAINS = ControllerConfig(k1=(0.8, 1.3, 0.6), k2=(0.05, 0.02, 0.1), kv=(1.0, 1.0, 1.0))


def _motion(ref_cfg, t0):
    """A smooth vehicle motion near the reference: eta(t), nu(t) = J(psi)^T eta_dot(t) (so eta_dot = J nu)."""
    def eta(t):
        eta_d = reference(t, ref_cfg)[0]
        wobble = jnp.stack([0.7 * jnp.sin(0.9 * t) + 0.4, -0.5 * jnp.cos(0.6 * t) + 0.2, 0.3 * jnp.sin(1.1 * t) - 0.1])
        return eta_d + wobble

    def nu(t):
        eta_dot = jax.jacfwd(eta)(t)
        return jnp.einsum("ji...,j...->i...", J(eta(t)[2]), eta_dot)

    return eta, nu


def _nu_c_and_rate(ref_cfg, t0):
    """At t0 along `_motion`: the law's nu_c and nu_c_dot, nu_c and its forward-mode derivative in t (the
    integral state moving at z_dot = e), nu and e."""
    eta, nu = _motion(ref_cfg, t0)
    z0 = jnp.asarray([0.3, -1.2, 0.5], t0.dtype)
    e0 = tracking_error(eta(t0), reference(t0, ref_cfg)[0])

    def nu_c(t):
        z = z0 + (t - t0) * e0  # z_dot = e at t0
        return virtual_control(eta(t), nu(t), z, reference(t, ref_cfg), GAINS).nu_c

    value, along = jax.jvp(nu_c, (t0,), (jnp.ones_like(t0),))
    trk = virtual_control(eta(t0), nu(t0), z0, reference(t0, ref_cfg), GAINS)
    return trk, value, along, nu(t0), e0


_check = cached_jit(_nu_c_and_rate, static_argnums=(0,))  # one program per family, loaded in a later run


@pytest.mark.parametrize("name", FAMILIES)
def test_nu_c_dot_equals_jvp_along_motion(name):
    with jax.enable_x64(True):
        ref_cfg = ReferenceConfig(reference=name, radius=12.0, omega=0.17, line_speed=1.3, line_heading=0.4)
        for t0 in (0.7, 9.3, 23.0):
            trk, value, along, nu0, e0 = _check(ref_cfg, jnp.asarray(t0, jnp.float64))
            assert along.dtype == jnp.float64
            np.testing.assert_allclose(np.asarray(trk.nu_c), np.asarray(value), rtol=1e-12)
            np.testing.assert_allclose(np.asarray(trk.nu_c_dot), np.asarray(along), rtol=1e-9, atol=1e-10)
            # the motion really exercises every term (nonzero yaw rate and error)
            assert abs(float(nu0[2])) > 1e-3 and float(jnp.max(jnp.abs(e0))) > 1e-2
    assert not jax.config.jax_enable_x64


def _simulator(cfg, steps):
    """f(key, offset): one rollout through closed_loop.measure/advance; records e, nu, nu_c, nu_c_dot, diverged."""
    def simulate(key, offset):
        scen, dstate = cl.draw_scenario(key, cfg)
        state = cl.initial_state(cfg, scen, dstate, offset=offset)

        def body(state, k):
            t = k.astype(cfg.jdtype) * cfg.dt
            meas = cl.measure(cfg, scen, state, t)
            nxt = cl.advance(cfg, scen, state, meas, jnp.zeros_like(meas.nu), jax.random.fold_in(key, k))
            return nxt, (meas.trk.e, meas.nu, meas.trk.nu_c, meas.trk.nu_c_dot, nxt.diverged)

        return jax.lax.scan(body, state, jnp.arange(steps))[1]
    return simulate


def _simulate(cfg, key, steps, offset=None):
    return jax.device_get(jax.jit(_simulator(cfg, steps))(key, offset))


def test_nu_c_dot_matches_finite_difference_of_simulation():
    with jax.enable_x64(True):
        cfg = cl.SimConfig(start="on-reference", dt=0.01, dtype="float64", controller=GAINS)
        e, nu, nu_c, nu_c_dot, diverged = _simulate(cfg, jax.random.key(3), 400,
                                                    offset=jnp.asarray([0.8, -0.5, 0.25], jnp.float64))
    assert not diverged.any()
    fd = (nu_c[2:] - nu_c[:-2]) / (2 * cfg.dt)
    scale = np.max(np.abs(nu_c_dot[1:-1]), axis=0)
    assert np.all(scale > 0.05)
    rel = np.max(np.abs(fd - nu_c_dot[1:-1]), axis=0) / scale
    assert np.all(rel < 1e-3), rel


def _exact(cfg):
    return cfg.replace(plant=cfg.plant.replace(eps_mass=0.0, eps_damp=0.0),
                       disturbance=cfg.disturbance.replace(disturbance="none"))


def test_exact_model_offset_start_converges():
    offset = jnp.asarray([1.0, -0.8, 0.3])
    base = _exact(cl.SimConfig(start="on-reference", dt=0.1))
    no_int = base.replace(controller=base.controller.replace(k2=(0.0, 0.0, 0.0)))
    both = jax.jit(lambda k: (_simulator(no_int, 250)(k, offset), _simulator(base, 300)(k, offset)))
    (e, *_, diverged), (e_int, *_, diverged_int) = jax.device_get(both(jax.random.key(0)))
    # without the integral term the error dies exponentially
    assert not diverged.any()
    np.testing.assert_allclose(e[0], np.asarray(offset), atol=1e-6)
    assert np.max(np.abs(e[-1])) < 1e-3, e[-1]
    assert np.max(np.abs(e[100])) < 2e-2 * np.max(np.abs(offset))
    # with the default integral gain only the slow mode (rate ~k2/k1) is left: ~1% of the offset
    assert not diverged_int.any()
    assert np.all(np.abs(e_int[-1]) < 0.03 * np.abs(np.asarray(offset))), e_int[-1]


def test_oracle_beats_nominal_by_100x_and_none_drifts():
    # paper d(t), damping error 0.25, mass error 0.01: below the ~1.2% at which the nominal law's heading loop
    # bifurcates (README), so the nominal law keeps its heading and the comparison is of tracking
    base = cl.SimConfig(start="on-reference", horizon=40.0, steady_t0=20.0)
    base = base.replace(plant=base.plant.replace(eps_mass=0.01))
    runs = [rollout.make_rollout(base.replace(controller=base.controller.replace(controller=c)), 4)
            for c in ("nominal", "oracle", "none")]
    results = jax.device_get([r(jax.random.key(7))[:2] for r in runs])
    nominal, oracle, none = (summarize(per, div) for per, div in results)
    assert nominal["outcomes"]["tracked"] == oracle["outcomes"]["tracked"] == 4
    for a in ("x", "y", "psi"):
        assert oracle["mse_steady"][a] * 100 < nominal["mse_steady"][a], (a, oracle, nominal)
        assert nominal["mse_steady"][a] < 5.0
    # with tau = 0 the vehicle drifts off the 20 m circle
    assert none["diverged"] < 4
    assert none["max_err"]["x"] > 10.0 or none["max_err"]["y"] > 10.0
    assert none["mse"]["x"] + none["mse"]["y"] > 100 * (nominal["mse"]["x"] + nominal["mse"]["y"])


def test_wrapped_heading_error():
    # heading errors across the +-pi seam are small, not ~2 pi
    e = tracking_error(jnp.asarray([0.0, 0.0, 3.1]), jnp.asarray([0.0, 0.0, -3.1]))
    assert float(e[2]) == pytest.approx(float(ssa(jnp.float32(6.2))), abs=1e-6)
    assert abs(float(e[2])) < 0.1


def test_the_oracle_feeds_the_disturbance_forward_at_mid_sample_and_cancels_a_current():
    """The oracle is the floor: the true model, the true disturbance and the current-relative velocity. Held over a
    sample, its feed-forward must be d at the sample's midpoint (the mean of a smooth d over the sample to second
    order): with the exact model the steady x and y MSE is ~1.5e-7 at dt 0.1; d at the sample's start leaves ~3e-4.
    In a steady 0.5 m/s current it cancels the drag on nu_r = nu - nu_current (~2e-5); drag on nu, or on
    nu + nu_current, leaves 1e-2 and more. Catches the feed-forward a half sample late, the oracle's nu_r of the
    wrong sign, and a backstepping law that ignores the nu_r it is given."""
    base = cl.SimConfig(start="on-reference", horizon=40.0, steady_t0=20.0)
    base = base.replace(controller=base.controller.replace(controller="oracle"))
    current = base.replace(disturbance=base.disturbance.replace(disturbance="current", current_sigma=0.0,
                                                                current_speed=0.5))
    runs = [rollout.make_rollout(c, 4) for c in (base, current)]
    (paper, _), (steady, _) = jax.device_get([r(jax.random.key(7))[:2] for r in runs])
    assert np.max(paper["mse_steady"][:2]) < 2e-6, paper["mse_steady"]
    assert np.max(steady["mse_steady"][:2]) < 1e-3, steady["mse_steady"]
