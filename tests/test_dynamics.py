"""Dynamics: rotation, Coriolis and damping products, energy decay, RK4 order, angle wrapping, float64."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import dynamics as dyn
from auvjax.disturbances import paper_force


def _mat(m):
    """(3, 3, N) -> (N, 3, 3)."""
    return np.moveaxis(np.asarray(m), -1, 0)


def _vec(v):
    """(3, N) -> (N, 3)."""
    return np.moveaxis(np.asarray(v), -1, 0)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def test_J_orthogonal_det_one(rng):
    psi = jnp.asarray(rng.uniform(-20, 20, 64), jnp.float32)
    Js = _mat(dyn.J(psi))
    assert Js.shape == (64, 3, 3)
    eye = np.broadcast_to(np.eye(3), Js.shape)
    np.testing.assert_allclose(Js @ np.swapaxes(Js, 1, 2), eye, atol=1e-6)
    np.testing.assert_allclose(np.swapaxes(Js, 1, 2) @ Js, eye, atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(Js), 1.0, atol=1e-6)
    # psi = pi/2 maps body surge onto earth +y
    np.testing.assert_allclose(np.asarray(dyn.J(jnp.float32(np.pi / 2))) @ [1.0, 0, 0], [0, 1, 0], atol=1e-6)


def test_cos_sin_float32_accurate_and_exact_in_float64(rng):
    # the float32 polynomial: every quadrant, the quadrant edges k pi/4, and headings up to 1e4 rad
    edges = np.arange(-40, 41) * (np.pi / 4)
    psi = np.concatenate([np.linspace(-1e4, 1e4, 200_001), rng.uniform(-7, 7, 10_000), edges]).astype(np.float32)
    c, s = jax.jit(dyn.cos_sin)(jnp.asarray(psi))
    assert c.dtype == s.dtype == jnp.float32
    exact = psi.astype(np.float64)
    assert np.abs(np.asarray(c, np.float64) - np.cos(exact)).max() < 2e-7
    assert np.abs(np.asarray(s, np.float64) - np.sin(exact)).max() < 2e-7
    # its derivative is the other function (jvp through the polynomial, not a library call)
    ds = jax.jvp(lambda x: dyn.cos_sin(x)[1], (jnp.asarray(psi[:1000]),), (jnp.ones(1000, jnp.float32),))[1]
    np.testing.assert_allclose(np.asarray(ds), np.cos(exact[:1000]), atol=3e-6)
    with jax.enable_x64(True):
        x = jnp.asarray(rng.uniform(-50, 50, 100), jnp.float64)
        c64, s64 = dyn.cos_sin(x)
        assert c64.dtype == jnp.float64
        np.testing.assert_array_equal(np.asarray(c64), np.cos(np.asarray(x)))
        np.testing.assert_array_equal(np.asarray(s64), np.sin(np.asarray(x)))


def test_rotate_matches_J(rng):
    psi = jnp.asarray(rng.uniform(-7, 7, 32), jnp.float32)
    v = jnp.asarray(rng.normal(size=(3, 32)) * 3, jnp.float32)
    c, s = jnp.cos(psi), jnp.sin(psi)
    Js, vs = _mat(dyn.J(psi)), _vec(v)
    np.testing.assert_allclose(_vec(dyn.rotate(c, s, v)), np.einsum("nij,nj->ni", Js, vs), atol=1e-5)
    np.testing.assert_allclose(_vec(dyn.rotate_T(c, s, v)), np.einsum("nji,nj->ni", Js, vs), atol=1e-5)
    # rotate_T undoes rotate
    np.testing.assert_allclose(np.asarray(dyn.rotate_T(c, s, dyn.rotate(c, s, v))), np.asarray(v), atol=1e-5)


def test_m2c_skew_and_power_free(rng):
    mass = jnp.asarray(rng.uniform(10, 800, (3, 1)), jnp.float32)
    nu = jnp.asarray(rng.normal(size=(3, 40)) * 2, jnp.float32)
    C = _mat(dyn.m2c(mass, nu))
    np.testing.assert_allclose(C + np.swapaxes(C, 1, 2), 0.0, atol=1e-4)
    nus = _vec(nu)
    power = np.einsum("ni,nij,nj->n", nus, C, nus)
    scale = np.einsum("ni,ni->n", nus, nus) * float(np.max(mass))
    assert np.all(np.abs(power) <= 1e-5 * scale)
    # and it is not trivially zero
    assert np.max(np.abs(C)) > 1.0


def test_coriolis_and_Dnu_match_matrices(rng):
    params = dyn.make_params()
    nu = jnp.asarray(rng.normal(size=(3, 40)) * 2, jnp.float32)
    mass = params.mass[:, None]
    C = _mat(dyn.m2c(mass, nu))
    np.testing.assert_allclose(_vec(dyn.coriolis(mass, nu)), np.einsum("nij,nj->ni", C, _vec(nu)), rtol=1e-5,
                               atol=1e-3)
    p2 = dyn.AUVParams(params.mass[:, None], params.damp_lin[:, None], params.damp_quad[:, None])
    D = _mat(dyn.Dmtrx(p2, nu))
    np.testing.assert_allclose(_vec(dyn.Dnu(p2, nu)), np.einsum("nij,nj->ni", D, _vec(nu)), rtol=1e-5, atol=1e-3)
    # D is diagonal with the linear plus |nu|-weighted quadratic damping
    np.testing.assert_allclose(np.diagonal(D, axis1=1, axis2=2),
                               _vec(p2.damp_lin + p2.damp_quad * jnp.abs(nu)), rtol=1e-6)


def _plant_f(params, tau_fn=None):
    def f(t, x):
        eta, nu = x
        c, s = jnp.cos(eta[2]), jnp.sin(eta[2])
        tau = jnp.zeros_like(nu) if tau_fn is None else tau_fn(t)
        return dyn.rotate(c, s, nu), dyn.nu_dot(params, nu, tau, jnp.zeros_like(nu))
    return f


def test_kinetic_energy_strictly_decays_unforced():
    params = dyn.make_params()
    f = _plant_f(params)
    x = (jnp.zeros(3), jnp.asarray([1.5, -0.8, 0.4]))
    step = jax.jit(lambda x, t: dyn.integrate(f, x, t, 0.1, 2))
    ke = [float(dyn.kinetic_energy(params, x[1]))]
    for k in range(150):
        x = step(x, 0.1 * k)
        ke.append(float(dyn.kinetic_energy(params, x[1])))
    ke = np.asarray(ke)
    assert np.all(np.diff(ke) < 0), "kinetic energy must strictly decrease without thrust or disturbance"
    assert ke[-1] < 0.2 * ke[0]
    assert ke[-1] > 0


def test_integrate_substeps_equals_repeated_rk4():
    params = dyn.make_params()
    f = _plant_f(params, paper_force)
    x0 = (jnp.asarray([0.0, 1.0, 0.3]), jnp.asarray([1.0, 0.5, -0.2]))
    got = dyn.integrate(f, x0, 2.0, 0.3, 3)
    x = x0
    for i in range(3):
        x = dyn.rk4(f, x, 2.0 + 0.1 * i, 0.1)
    for a, b in zip(got, x):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_rk4_fourth_order_global_error():
    with jax.enable_x64(True):
        # smooth case: linear damping only (no |nu|), Coriolis coupling, time-varying force (checks stage times)
        params = dyn.make_params(damp_quad=(0.0, 0.0, 0.0), dtype=jnp.float64)
        f = _plant_f(params, lambda t: 0.1 * paper_force(t) + jnp.asarray([30.0, 0.0, 0.0]))
        x0 = (jnp.zeros(3, jnp.float64), jnp.asarray([0.5, 0.2, 0.1], jnp.float64))
        T = 6.0

        steps = (60, 120, 240, 4800)  # the last is the reference solution
        finals = jax.jit(lambda x: [dyn.integrate(f, x, 0.0, T, n) for n in steps])(x0)  # one compile
        assert finals[0][0].dtype == jnp.float64
        sols = [np.concatenate([np.asarray(eta), np.asarray(nu)]) for eta, nu in finals]
        errs = [np.max(np.abs(sol - sols[-1])) for sol in sols[:-1]]
    ratios = [errs[0] / errs[1], errs[1] / errs[2]]
    assert errs[2] > 1e-12, errs  # above round-off, so the ratio means something
    for r in ratios:
        assert 12.0 < r < 20.0, (errs, ratios)
    assert not jax.config.jax_enable_x64


def test_ssa_wraps_and_is_identity_inside(rng):
    a = jnp.asarray(rng.uniform(-60, 60, 20000), jnp.float32)
    w = np.asarray(dyn.ssa(a))
    pi32 = np.float32(np.pi)
    assert np.all(w >= -pi32) and np.all(w < pi32)
    k = (np.asarray(a, np.float64) - w) / (2 * np.pi)
    np.testing.assert_allclose(k, np.round(k), atol=1e-5)
    inside = jnp.asarray(rng.uniform(-3.1, 3.1, 1000), jnp.float32)
    np.testing.assert_allclose(np.asarray(dyn.ssa(inside)), np.asarray(inside), atol=1e-6)
    # the half-open end: +pi maps to -pi, -pi stays
    assert float(dyn.ssa(jnp.float32(np.pi))) == pytest.approx(-np.pi, abs=1e-6)
    assert float(dyn.ssa(jnp.float32(-np.pi))) == pytest.approx(-np.pi, abs=1e-6)
    assert float(dyn.ssa(jnp.float32(2 * np.pi + 0.5))) == pytest.approx(0.5, abs=1e-5)


def test_float64_end_to_end_and_no_leak():
    from auvjax import closed_loop as cl
    from auvjax import rollout
    from auvjax.stats import summarize

    with jax.enable_x64(True):
        cfg = cl.SimConfig(dtype="float64", start="on-reference", horizon=3.0, steady_t0=1.0)
        per, diverged, trace = rollout.make_rollout(cfg, 2, trajectory=True)(jax.random.key(0))
        assert per["mse"].dtype == jnp.float64
        assert per["energy"].dtype == jnp.float64
        assert trace.eta.dtype == jnp.float64
        summary = summarize(jax.device_get(per), jax.device_get(diverged))
    assert summary["diverged"] == 0
    assert all(np.isfinite(summary["mse"][a]) and summary["mse"][a] > 0 for a in ("x", "y", "psi"))
    # x64 did not leak out of the context
    assert not jax.config.jax_enable_x64
    assert jnp.ones(2).dtype == jnp.float32
    with pytest.raises(ValueError):
        _ = cl.SimConfig(dtype="float64").jdtype
