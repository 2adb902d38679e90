"""Backstepping tracking law (paper eqs. 7-10) with the stable sign convention, plus `oracle` and `none`."""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from auvjax.config import field
from auvjax.dynamics import AUVParams, column, cos_sin, hydro, rotate, rotate_T, ssa

CONTROLLERS = ("nominal", "oracle", "none")


@struct.dataclass
class ControllerConfig:
    """Which law drives the vehicle and its gains."""

    controller: str = field("nominal", "nominal: backstepping on the nominal model; oracle: the same law with the true "
                            "model and the true disturbance fed forward (the floor); none: tau = 0",
                            static=True, choices=CONTROLLERS)
    k1: tuple = field((1.0, 1.0, 1.0), "position gain k1 (diagonal) [1/s]", low=0.0, high=1e3)
    k2: tuple = field((0.01, 0.01, 0.01), "integral gain k2 (diagonal) [1/s^2]", low=0.0, high=1e3)
    kv: tuple = field((1.0, 1.0, 1.0), "velocity-loop gain (implicitly 1 in eq. 10) [1/s]", low=0.0, high=1e3)


@struct.dataclass
class Tracking:
    """Tracking quantities at one sample: error e = eta - eta_d (psi wrapped), virtual control nu_c and its rate."""

    e: jax.Array
    nu_c: jax.Array
    nu_c_dot: jax.Array


def tracking_error(eta, eta_d):
    """e = eta - eta_d with the heading error wrapped by ssa."""
    return jnp.stack([eta[0] - eta_d[0], eta[1] - eta_d[1], ssa(eta[2] - eta_d[2])])


def virtual_control(eta, nu, z, ref, cfg: ControllerConfig) -> Tracking:
    """nu_c = J^T (eta_d_dot - k1 e - k2 z) and its exact time derivative along the motion (closed form)."""
    eta_d, eta_d_dot, eta_d_ddot = ref
    k1, k2 = column(cfg.k1, eta), column(cfg.k2, eta)
    c, s = cos_sin(eta[2])
    e = tracking_error(eta, eta_d)
    w = eta_d_dot - k1 * e - k2 * z
    e_dot = rotate(c, s, nu) - eta_d_dot
    w_dot = eta_d_ddot - k1 * e_dot - k2 * e
    r = nu[2]
    dJT_w = r * jnp.stack([-s * w[0] + c * w[1], -c * w[0] - s * w[1], jnp.zeros_like(w[2])])
    return Tracking(e=e, nu_c=rotate_T(c, s, w), nu_c_dot=dJT_w + rotate_T(c, s, w_dot))


def backstepping(model: AUVParams, nu, trk: Tracking, cfg: ControllerConfig, nu_r=None):
    """tau = M (nu_c_dot - kv (nu - nu_c)) + C(nu_r) nu_r + D(nu_r) nu_r (eq. 10; nu_r = nu without a known current)."""
    kv = column(cfg.kv, nu)
    return model.mass * (trk.nu_c_dot - kv * (nu - trk.nu_c)) + hydro(model, nu if nu_r is None else nu_r)
