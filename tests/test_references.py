"""References: the analytic derivatives equal autodiff of eta_d(t); headings point where the path goes."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax.dynamics import ssa
from auvjax.references import REFERENCES, ReferenceConfig, reference

TIMES = (0.0, 1.3, 7.9, 15.0, 31.4, 52.0, 88.8)
# non-default sizes so a missing factor of R or omega cannot hide
SHAPED = dict(radius=7.5, omega=0.23, line_speed=1.7, line_heading=0.6)


@pytest.mark.parametrize("name", REFERENCES)
def test_derivatives_match_autodiff(name):
    with jax.enable_x64(True):
        cfg = ReferenceConfig(reference=name, **SHAPED)
        pos = lambda t: reference(t, cfg)[0]
        vel = lambda t: reference(t, cfg)[1]
        d_pos, d_vel = jax.jit(jax.jacfwd(pos)), jax.jit(jax.jacfwd(vel))
        for t in TIMES:
            t = jnp.asarray(t, jnp.float64)
            eta_d, eta_d_dot, eta_d_ddot = reference(t, cfg)
            assert eta_d.dtype == jnp.float64 and eta_d.shape == (3,)
            np.testing.assert_allclose(np.asarray(eta_d_dot), np.asarray(d_pos(t)), rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(np.asarray(eta_d_ddot), np.asarray(d_vel(t)), rtol=1e-9, atol=1e-9)
    assert not jax.config.jax_enable_x64


@pytest.mark.parametrize("name", ["tangent-circle", "lemniscate", "line"])
def test_heading_is_direction_of_motion(name):
    cfg = ReferenceConfig(reference=name, **SHAPED)
    t = jnp.linspace(0.0, 60.0, 301)
    eta_d, eta_d_dot, _ = reference(t, cfg)
    course = jnp.arctan2(eta_d_dot[1], eta_d_dot[0])
    np.testing.assert_allclose(np.asarray(ssa(eta_d[2] - course)), 0.0, atol=1e-4)
    # the speed along the path is nonzero, so the course is well defined
    assert float(jnp.min(jnp.hypot(eta_d_dot[0], eta_d_dot[1]))) > 0.1


def test_paper_circle_is_sideways_and_on_radius():
    cfg = ReferenceConfig()  # the paper: R = 20, omega = 0.1, psi_d = 0.1 t
    t = jnp.linspace(0.0, 60.0, 301)
    eta_d, eta_d_dot, _ = reference(t, cfg)
    np.testing.assert_allclose(np.asarray(jnp.hypot(eta_d[0], eta_d[1])), 20.0, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(eta_d[2]), np.asarray(0.1 * t), rtol=1e-6)
    course = jnp.arctan2(eta_d_dot[1], eta_d_dot[0])
    # the paper's heading lags the course by a quarter turn: pure sway at 2 m/s
    np.testing.assert_allclose(np.asarray(ssa(course - eta_d[2])), np.pi / 2, atol=1e-4)
    np.testing.assert_allclose(np.asarray(jnp.hypot(eta_d_dot[0], eta_d_dot[1])), 2.0, rtol=1e-5)


def test_unknown_reference_raises():
    with pytest.raises(ValueError):
        reference(0.0, ReferenceConfig(reference="spiral"))
