"""Sensor noise on the measured pose eta and velocity nu: a constant bias per rollout plus white noise per sample.

    eta_m = eta + b_eta + w_eta,    nu_m = nu + b_nu + w_nu,
    b ~ N(0, diag(bias_std^2)) once per rollout,    w ~ N(0, diag(white_std^2)) afresh every sample,

per axis (x [m], y [m], psi [rad]; u, v [m/s], r [rad/s]). The controller, the observer and the compensator see only
the measurement; the tracking metrics and the reward use the true state. Arrays are stacked as (2, 3): row 0 for
eta, row 1 for nu, any batch axes last.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from auvjax.config import field

BIAS_SALT, WHITE_SALT = 0x5E_0001, 0x5E_0002  # folded into a scenario's or a step's key: other draws stay unchanged


@struct.dataclass
class SensorConfig:
    """Whether eta and nu are measured through noisy sensors, and the noise's size per axis."""

    sensor_noise: bool = field(False, "measure eta and nu with a per-rollout bias plus white noise (the sizes "
                               "below); off: the controller sees the true state", static=True)
    eta_white: tuple = field((0.0, 0.0, 0.0), "std of the white noise on the measured eta [m, m, rad]", low=0.0,
                             high=1e3)
    eta_bias: tuple = field((0.0, 0.0, 0.0), "std of the per-rollout constant bias on the measured eta [m, m, rad]",
                            low=0.0, high=1e3)
    nu_white: tuple = field((0.0, 0.0, 0.0), "std of the white noise on the measured nu [m/s, m/s, rad/s]", low=0.0,
                            high=1e3)
    nu_bias: tuple = field((0.0, 0.0, 0.0), "std of the per-rollout constant bias on the measured nu "
                           "[m/s, m/s, rad/s]", low=0.0, high=1e3)


def _normal(key, std, dtype):
    """std * N(0, 1) of shape (2, 3) for one key, (2, 3, N) for a batch of N keys."""
    if key.ndim:
        return jax.vmap(lambda k: _normal(k, std, dtype), out_axes=-1)(key)
    return jnp.asarray(std, dtype) * jax.random.normal(key, (2, 3), dtype)


def draw_bias(key, cfg: SensorConfig, dtype):
    """One rollout's constant sensor biases (2, 3) from its scenario key (zeros without sensor noise)."""
    if not cfg.sensor_noise:
        return jnp.zeros((2, 3), dtype)
    return _normal(jax.random.fold_in(key, BIAS_SALT), (cfg.eta_bias, cfg.nu_bias), dtype)


def draw_white(key, cfg: SensorConfig, like):
    """The next sample's white noise, shaped like `like` (2, 3, *batch), from the step's key (or keys)."""
    if not cfg.sensor_noise:
        return jnp.zeros_like(like)
    salted = jax.vmap(jax.random.fold_in, (0, None))(key, WHITE_SALT) if key.ndim else \
        jax.random.fold_in(key, WHITE_SALT)
    return _normal(salted, (cfg.eta_white, cfg.nu_white), like.dtype)


def measured(eta, nu, bias, white):
    """(eta_m, nu_m): the true eta and nu plus bias and white noise."""
    return eta + bias[0] + white[0], nu + bias[1] + white[1]
