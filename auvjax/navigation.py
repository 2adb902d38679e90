"""Navigation filter: a Kalman filter on eta and nu that fuses the position fix eta_m with the DVL / gyro velocity
nu_m at the sensors' white-noise levels, one decoupled two-state filter per earth-frame axis (x, y, psi).

Per axis i the state is [p, w]: p = eta_i and w = eta_dot_i, the earth-frame rate (w = J(psi) nu). The model is a
discrete white-noise acceleration at the sample time T, with an optional known acceleration u (earth frame; zero
unless the caller feeds, say, the nominal model's prediction) and an unknown a ~ N(0, q^2) (nav_accel_std):

    p+ = p + T w + T^2/2 (u + a),    w+ = w + T (u + a),    F = [[1, T], [0, 1]],
    Q = q^2 [[T^4/4, T^3/2], [T^3/2, T^2]].

Predict (each covariance is stored as its three unique entries P_pp, P_pw, P_ww, shaped like p):

    x- = F x + [T^2/2, T] u,    P- = F P F' + Q:
    P_pp- = P_pp + 2 T P_pw + T^2 P_ww + q^2 T^4/4,    P_pw- = P_pw + T P_ww + q^2 T^3/2,    P_ww- = P_ww + q^2 T^2.

Both components are measured every sample (H = I): p_m = eta_m_i with variance r_p = eta_white_i^2, and
w_m = (J(psi) nu_m)_i with variance r_w. For x and y, r_w is the diagonal of the rotated DVL covariance,
c^2 su^2 + s^2 sv^2 and s^2 su^2 + c^2 sv^2 (c, s of psi; su, sv = nu_white[0], nu_white[1]); its cross term
c s (su^2 - sv^2) couples the x and y filters and is ignored (each axis's own error variance is still exact: it only
loses the x-y correlation, nothing when su = sv). For psi, w_m = r_m with r_w = nu_white[2]^2. Gain and update with
the innovation y = [p_m - p-, w_m - w-] (the heading's p_m - p- through ssa, so a heading fix reported in [-pi, pi)
is fine; the estimate itself stays continuous like the plant's psi) and the innovation covariance S = P- + R:

    det S = det P- + P_pp- r_w + r_p P_ww- + r_p r_w,
    K = P- S^-1 = [[det P- + P_pp- r_w, r_p P_pw-], [r_w P_pw-, det P- + r_p P_ww-]] / det S,
    x+ = x- + K y,    P+ = (I - K) P- = R K':  P_pp+ = r_p K_pp,  P_pw+ = r_p K_wp,  P_ww+ = r_w K_ww.

This closed form subtracts nowhere, and det P- comes from the posterior by the determinant lemma (Q = q^2 g g',
g = [T^2/2, T], det F = 1):

    det P- = det P + q^2 (T^2 P_pp + T^3 P_pw + T^4/4 P_ww),

not as P_pp- P_ww- - P_pw-^2, whose float32 rounding (relative to Q's entries) swamps its true value when R is
small; det P is clamped at 0 against rounding. So P+ stays symmetric and positive in float32 even for a tiny R.
A zero noise level is floored at the variance VAR_FLOOR (std 1e-6 in the axis's unit): the filter then passes the
measurement through, up to its model's residual over one sample.

The heading is updated first and its posterior psi+ rotates nu_m into the earth frame for x and y (psi+ is less
noisy than psi_m: the gyro has been fused in). Neglected: the rotation's own error (about |w| sqrt(P_pp,psi) in
the rate), the x-y cross term above, and the sensors' constant biases (white noise only): a rate bias enters the
position estimate for about 5 s at the realistic levels, and a heading bias turns the DVL's velocity
(docs/navigation.md: with the realistic scenario's biases the filtered position is worse than the raw fix).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from auvjax.config import field
from auvjax.dynamics import column, cos_sin, rotate, rotate_T, ssa
from auvjax.sensors import SensorConfig

NAVIGATIONS = ("none", "kalman")
VAR_FLOOR = 1e-12  # the smallest measurement variance: a zero noise level never divides by zero


@struct.dataclass
class NavigationConfig:
    """Whether the loop sees the raw measurement or the navigation filter's estimate, and the filter's model."""

    navigation: str = field("none", "what the controller sees: the raw measured eta and nu (none) or the Kalman "
                            "filter's estimate fusing the position fix with the DVL / gyro velocity (kalman; "
                            "docs/navigation.md)", static=True, choices=NAVIGATIONS)
    nav_accel_std: tuple = field((1.0, 1.0, 0.5), "process noise: std of the unmodelled acceleration per axis "
                                 "[m/s^2, m/s^2, rad/s^2] (default: the paper's disturbance over the mass, "
                                 "200/217, 600/593, 14/29)", low=0.0, high=1e3)


@struct.dataclass
class NavState:
    """The filter's estimate (eta_hat, earth-frame rate w_hat = J(psi) nu_hat) and per-axis covariance entries."""

    eta_hat: jax.Array
    w_hat: jax.Array
    P_pp: jax.Array
    P_pw: jax.Array
    P_ww: jax.Array


def _variances(sensors_cfg: SensorConfig, like):
    """The floored measurement variances (eta_white^2, nu_white^2) shaped like `like`; the floor alone without
    sensor noise (the measurement is then the truth)."""
    if not sensors_cfg.sensor_noise:
        floor = jnp.full_like(like, VAR_FLOOR)
        return floor, floor
    return tuple(jnp.broadcast_to(jnp.maximum(column(std, like) ** 2, VAR_FLOOR), like.shape)
                 for std in (sensors_cfg.eta_white, sensors_cfg.nu_white))


def _earth_rate(psi, nu_m, r_nu):
    """The measured earth-frame rate J(psi) nu_m and its per-axis variance (the rotated DVL covariance's
    diagonal; r_nu = nu_white^2)."""
    c, s = cos_sin(psi)
    r_w = jnp.stack([c * c * r_nu[0] + s * s * r_nu[1], s * s * r_nu[0] + c * c * r_nu[1], r_nu[2]])
    return rotate(c, s, nu_m), r_w


def initial(eta_m, nu_m, sensors_cfg: SensorConfig) -> NavState:
    """The filter at the first measurement: its estimate is the measurement, its covariance the measurement's."""
    r_p, r_nu = _variances(sensors_cfg, eta_m)
    w_m, r_w = _earth_rate(eta_m[2], nu_m, r_nu)
    return NavState(eta_m, w_m, r_p, jnp.zeros_like(r_p), r_w)


def _predict(state: NavState, dt, q, accel):
    """x- = F x + [T^2/2, T] u, P- = F P F' + Q over one sample, and det P- (by the determinant lemma)."""
    q2 = q * q
    pp, pw, ww = state.P_pp, state.P_pw, state.P_ww
    det_p = jnp.maximum(pp * ww - pw * pw, 0.0) + q2 * (dt * dt * pp + dt ** 3 * pw + dt ** 4 / 4 * ww)
    prior = NavState(state.eta_hat + dt * state.w_hat + 0.5 * dt * dt * accel, state.w_hat + dt * accel,
                     pp + 2 * dt * pw + dt * dt * ww + q2 * dt ** 4 / 4, pw + dt * ww + q2 * dt ** 3 / 2,
                     ww + q2 * dt * dt)
    return prior, det_p


def _correct(prior: NavState, det_p, y_p, y_w, r_p, r_w) -> NavState:
    """x+ = x- + K y and P+ = R K' with K = P- (P- + R)^-1, in closed form per axis (det_p = det P-)."""
    pp, pw, ww = prior.P_pp, prior.P_pw, prior.P_ww
    det_s = det_p + pp * r_w + r_p * ww + r_p * r_w  # det S, S = P- + R the innovation covariance
    k_pp, k_pw = (det_p + pp * r_w) / det_s, r_p * pw / det_s
    k_wp, k_ww = r_w * pw / det_s, (det_p + r_p * ww) / det_s
    return NavState(prior.eta_hat + k_pp * y_p + k_pw * y_w, prior.w_hat + k_wp * y_p + k_ww * y_w,
                    r_p * k_pp, r_p * k_wp, r_w * k_ww)


def step(state: NavState, eta_m, nu_m, dt, sensors_cfg: SensorConfig, nav_cfg: NavigationConfig,
         accel=None) -> NavState:
    """Predict one sample (with the known earth-frame acceleration `accel`, default zero), then update with the new
    measurement: the heading first, whose posterior rotates nu_m for x and y."""
    accel = jnp.zeros_like(state.w_hat) if accel is None else accel
    prior, det_p = _predict(state, dt, column(nav_cfg.nav_accel_std, state.eta_hat), accel)
    r_p, r_nu = _variances(sensors_cfg, eta_m)
    row = lambda tree, i: jax.tree.map(lambda a: a[i], tree)
    heading = _correct(row(prior, 2), det_p[2], ssa(eta_m[2] - prior.eta_hat[2]), nu_m[2] - prior.w_hat[2], r_p[2],
                       r_nu[2])
    w_m, r_w = _earth_rate(heading.eta_hat, nu_m, r_nu)
    planar = _correct(row(prior, slice(0, 2)), det_p[:2], eta_m[:2] - prior.eta_hat[:2], w_m[:2] - prior.w_hat[:2],
                      r_p[:2], r_w[:2])
    return jax.tree.map(lambda xy, psi: jnp.concatenate([xy, psi[None]]), planar, heading)


def estimate(state: NavState):
    """(eta_hat, nu_hat) with nu_hat = J(psi_hat)^T w_hat."""
    return state.eta_hat, rotate_T(*cos_sin(state.eta_hat[2]), state.w_hat)


def steady_covariance(dt, q, r_p, r_w):
    """The steady posterior covariance [[P_pp, P_pw], [P_pw, P_ww]] of one axis (accel std q, measurement
    variances r_p, r_w): the discrete algebraic Riccati equation solved by doubling in numpy float64."""
    f = np.array([[1.0, dt], [0.0, 1.0]])
    g = np.array([[dt * dt / 2], [dt]])
    r = np.diag([max(r_p, VAR_FLOOR), max(r_w, VAR_FLOOR)])
    # Structure-preserving doubling for the prior X = F X (I + G X)^-1 F' + Q, G = H' R^-1 H (H = I):
    # A_0 = F', G_0 = R^-1, H_0 = Q; H_k -> X quadratically (Chu, Fan and Lin 2005).
    a, gk, hk = f.T, np.linalg.inv(r), q * q * (g @ g.T)
    eye = np.eye(2)
    for _ in range(64):
        w = np.linalg.inv(eye + gk @ hk)
        a, gk, h_next = a @ w @ a, gk + a @ w @ gk @ a.T, hk + a.T @ hk @ w @ a
        done = np.allclose(h_next, hk, rtol=1e-15, atol=0.0)
        hk = h_next
        if done:
            break
    post = hk @ np.linalg.inv(hk + r) @ r  # the posterior X - X (X + R)^-1 X = X (X + R)^-1 R
    return 0.5 * (post + post.T)
