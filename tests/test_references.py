"""References: the analytic derivatives equal autodiff of eta_d(t) for every family, fixed or drawn; headings point
where the path goes; drawn paths respect their ranges; a mixed batch is each rollout's own path."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import rollout
from auvjax.dynamics import ssa
from auvjax.programs import cached_jit
from auvjax.references import FAMILIES, ReferenceConfig, draw_path, parse_families, reference

TIMES = (0.0, 1.3, 7.9, 15.0, 31.4, 52.0, 88.8)
# non-default sizes so a missing factor of R or omega cannot hide
SHAPED = dict(radius=7.5, omega=0.23, line_speed=1.7, line_heading=0.6)
DRAWN = dict(random_path=True, size_range=(7.0, 13.0), speed_range=(0.6, 1.7))


def _with_autodiff(cfg, t, path):
    """eta_d, eta_d_dot, eta_d_ddot at each of the times `t`, and the forward-mode derivatives in t of the first
    two."""
    one = lambda s: reference(s, cfg, path)
    return jax.vmap(lambda s: (one(s), jax.jacfwd(lambda u: one(u)[:2])(s)))(t)


_derivatives = cached_jit(_with_autodiff, static_argnums=(0,))  # one program per family, loaded in a later run


def _check_derivatives(cfg, path=None):
    (eta_d, eta_d_dot, eta_d_ddot), (d_pos, d_vel) = _derivatives(cfg, jnp.asarray(TIMES, jnp.float64), path)
    assert eta_d.dtype == jnp.float64 and eta_d.shape == (len(TIMES), 3)
    np.testing.assert_allclose(np.asarray(eta_d_dot), np.asarray(d_pos), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(eta_d_ddot), np.asarray(d_vel), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("name", FAMILIES)
def test_derivatives_match_autodiff(name):
    """Fails for a wrong sign or a missing factor in any family's eta_d_dot or eta_d_ddot (e.g. +R w^2 in the
    circle's acceleration, a wrong third derivative in a tangent heading's psi_d_ddot), fixed or drawn."""
    with jax.enable_x64(True):
        _check_derivatives(ReferenceConfig(reference=name, **SHAPED))
        cfg = ReferenceConfig(reference=name, **DRAWN)
        for i in range(3):
            _check_derivatives(cfg, draw_path(jax.random.key(i), cfg, jnp.float64))
    assert not jax.config.jax_enable_x64


@pytest.mark.parametrize("name", [f for f in FAMILIES if f != "circle"])
def test_heading_is_direction_of_motion(name):
    """Fails if a tangent heading lags the course (the paper's sideways psi_d = omega t on the wrong family) or the
    rotation of the path's frame is left out of psi_d."""
    cfg = ReferenceConfig(reference=name, **DRAWN)
    t = jnp.linspace(0.0, 60.0, 301)
    for i in range(3):
        path = draw_path(jax.random.key(i), cfg)
        eta_d, eta_d_dot, _ = (jax.vmap(lambda s: reference(s, cfg, path), out_axes=-1)(t))
        course = jnp.arctan2(eta_d_dot[1], eta_d_dot[0])
        np.testing.assert_allclose(np.asarray(ssa(eta_d[2] - course)), 0.0, atol=1e-4)
        # the speed along the path is nonzero, so the course is well defined
        assert float(jnp.min(jnp.hypot(eta_d_dot[0], eta_d_dot[1]))) > 0.05


def test_paper_circle_is_sideways_and_on_radius():
    """Fails if the default reference stops being the paper's circle (R = 20, omega = 0.1, psi_d = 0.1 t)."""
    cfg = ReferenceConfig()
    t = jnp.linspace(0.0, 60.0, 301)
    eta_d, eta_d_dot, _ = reference(t, cfg)
    np.testing.assert_allclose(np.asarray(jnp.hypot(eta_d[0], eta_d[1])), 20.0, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(eta_d[2]), np.asarray(0.1 * t), rtol=1e-6)
    course = jnp.arctan2(eta_d_dot[1], eta_d_dot[0])
    # the paper's heading lags the course by a quarter turn: pure sway at 2 m/s
    np.testing.assert_allclose(np.asarray(ssa(course - eta_d[2])), np.pi / 2, atol=1e-4)
    np.testing.assert_allclose(np.asarray(jnp.hypot(eta_d_dot[0], eta_d_dot[1])), 2.0, rtol=1e-5)


def test_drawn_paths_respect_their_ranges():
    """Fails if the size or speed is drawn from the wrong range, the direction is never reversed, or a drawn circle's
    rate is not speed / size (so its speed along the path leaves the range)."""
    cfg = ReferenceConfig(reference="tangent-circle", **DRAWN)
    paths = jax.vmap(lambda k: draw_path(k, cfg))(jax.random.split(jax.random.key(3), 512))
    size, speed, rate = (np.asarray(v) for v in (paths.size, paths.speed, paths.rate))
    assert size.min() >= 7.0 and size.max() <= 13.0 and speed.min() >= 0.6 and speed.max() <= 1.7
    assert 0.35 < np.mean(rate > 0) < 0.65
    eta_d_dot = jax.vmap(lambda p: reference(5.0, cfg, p)[1])(paths)
    np.testing.assert_allclose(np.hypot(eta_d_dot[:, 0], eta_d_dot[:, 1]), speed, rtol=1e-5)
    assert np.ptp(np.asarray(paths.rotation)) > 5.0  # placed at any rotation


@functools.partial(cached_jit, static_argnums=(0,))
def _each_alone(cfg, t, paths):
    """The reference of each path of the batch (batch last) evaluated on its own under the one-family `cfg`."""
    return jax.vmap(lambda p: reference(t, cfg, p), in_axes=-1, out_axes=-1)(paths)


def test_mixed_batch_is_each_rollouts_own_path():
    """A batch mixing every family, evaluated natively on (3, N), equals each path evaluated alone as a one-family
    reference: fails if the mask picks a family by its position in --families instead of its index in FAMILIES, or
    the batch is evaluated with one rollout's path."""
    mix = "+".join(reversed(FAMILIES))
    cfg = ReferenceConfig(reference="mix", families=mix, **DRAWN)
    paths = jax.vmap(lambda k: draw_path(k, cfg), out_axes=-1)(jax.random.split(jax.random.key(5), 64))
    assert len(set(np.asarray(paths.family).tolist())) == len(FAMILIES)
    t = jnp.asarray(12.5)
    batch = reference(t, cfg, paths)
    assert batch[0].shape == (3, 64)
    alone = {f: _each_alone(cfg.replace(reference=f), t, paths) for f in FAMILIES}  # every path as if of family f
    for i in range(64):
        for b, a in zip(batch, alone[FAMILIES[int(paths.family[i])]]):
            np.testing.assert_allclose(np.asarray(b[:, i]), np.asarray(a[:, i]), rtol=1e-5, atol=1e-5)


def test_unknown_reference_and_families_raise():
    """Fails if a misspelt family passes silently."""
    with pytest.raises(ValueError):
        reference(0.0, ReferenceConfig(reference="ellipse"))
    for bad in ("", "circle+ellipse", "line+line"):
        with pytest.raises(ValueError):
            parse_families(bad)
    assert parse_families("line+spiral") == ("line", "spiral")


def test_bad_families_flag_is_one_line_and_exit_2(capsys, tmp_path):
    """Fails if a bad --families reaches JAX (a traceback) instead of one line naming the flag and exit code 2."""
    with pytest.raises(SystemExit) as err:
        rollout.main(["--reference", "mix", "--families", "circle+ellipse", "--out", str(tmp_path)])
    assert err.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "--families" in lines[0]
