"""Backstepping tracking law (paper eqs. 7-10) with the stable sign convention, its disturbance-observer (`dob`) and
sliding-mode (`smc`) variants, plus `oracle` and `none`.

All laws share the virtual control nu_c = J(psi)^T (eta_d_dot - k1 e - k2 int e) and the velocity error
s = nu - nu_c (the sliding variable: J(psi) s = e_dot + k1 e + k2 int e):
- nominal: tau = M_hat (nu_c_dot - kv s) + C_hat(nu) nu + D_hat(nu) nu (eq. 10);
- dob: the same minus d_hat, the lumped disturbance (model error + d) estimated by `auvjax.observer`;
- smc: the same minus K sat(s / phi), a switching term of gain K with a boundary layer of width phi
  (sat(x) = clip(x, -1, 1): linear inside the layer, so the law does not chatter).
Any of them may invert the thrusters' first-order lag (`--actuator lead`, `auvjax/actuator.py`).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from auvjax.actuator import ACTUATORS
from auvjax.config import field
from auvjax.dynamics import AUVParams, column, cos_sin, hydro, rotate, rotate_T, ssa

CONTROLLERS = ("nominal", "dob", "smc", "oracle", "none")


@struct.dataclass
class ControllerConfig:
    """Which law drives the vehicle and its gains."""

    controller: str = field("nominal", "nominal: backstepping on the nominal model; dob: the same with the lumped "
                            "disturbance estimated by a nonlinear disturbance observer fed forward; smc: the same "
                            "with a sliding-mode term K sat(s / phi) on s = nu - nu_c; oracle: the same law with the "
                            "true model and the true disturbance fed forward (the floor); none: tau = 0",
                            static=True, choices=CONTROLLERS)
    k1: tuple = field((1.0, 1.0, 1.0), "position gain k1 (diagonal) [1/s]", low=0.0, high=1e3)
    k2: tuple = field((0.01, 0.01, 0.01), "integral gain k2 (diagonal) [1/s^2]", low=0.0, high=1e3)
    kv: tuple = field((1.0, 1.0, 1.0), "velocity-loop gain (implicitly 1 in eq. 10) [1/s]", low=0.0, high=1e3)
    dob_bandwidth: tuple = field((2.0, 2.0, 2.0), "dob: bandwidth l of the disturbance observer per axis (its "
                                 "estimate converges to a constant disturbance as exp(-l t)) [rad/s]",
                                 low=0.0, high=1e3)
    smc_gain: tuple = field((300.0, 800.0, 40.0), "smc: switching gain K per axis [N, N, N m]", low=0.0, high=1e6)
    smc_width: tuple = field((0.5, 0.5, 0.5), "smc: boundary-layer width phi on s = nu - nu_c [m/s, m/s, rad/s] "
                             "(inside it the term is the linear gain K / phi)", low=1e-6, high=1e3)
    actuator: str = field("none", "the law's thrust-lag inversion (auvjax/actuator.py), on any law: none (the law's "
                          "tau is commanded as is); lead (tau + lag_hat d tau / dt, the rate a filtered backward "
                          "difference; the disturbance observer then sees the lag model's delivered thrust, not the "
                          "command)", static=True, choices=ACTUATORS)
    lag_hat: tuple = field((0.2, 0.2, 0.2), "the law's model of the thrust lag's time constant per axis [s] (the "
                           "realistic scenario's is 0.2 s)", low=0.0, high=100.0)
    lead_filter: tuple = field((0.0, 0.0, 0.0), "lead: time constant of the low-pass on the law's rate d tau / dt "
                               "per axis [s] (0: the raw backward difference)", low=0.0, high=100.0)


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


def sliding_term(nu, trk: Tracking, cfg: ControllerConfig):
    """The sliding-mode correction -K sat(s / phi) on s = nu - nu_c, sat = clip to [-1, 1] (the boundary layer)."""
    s = nu - trk.nu_c
    return -column(cfg.smc_gain, nu) * jnp.clip(s / column(cfg.smc_width, nu), -1.0, 1.0)
