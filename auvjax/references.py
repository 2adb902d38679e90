"""Desired trajectories eta_d(t) with analytic first and second derivatives."""
from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from auvjax.config import field

REFERENCES = ("circle", "tangent-circle", "lemniscate", "line")


@struct.dataclass
class ReferenceConfig:
    """Which path to follow and its size."""

    reference: str = field("circle", "desired trajectory: circle (paper, psi_d = omega t), tangent-circle, lemniscate, line",
                           static=True, choices=REFERENCES)
    radius: float = field(20.0, "circle radius / lemniscate half-width [m]", low=0.1, high=1e4)
    omega: float = field(0.1, "angular rate of the circle / lemniscate [rad/s]", low=1e-4, high=10.0)
    line_speed: float = field(1.0, "speed along the straight line [m/s]", low=0.0, high=50.0)
    line_heading: float = field(0.0, "course of the straight line [rad]", low=-10.0, high=10.0)


def _circle(t, cfg, heading_offset):
    R, w = cfg.radius, cfg.omega
    c, s = jnp.cos(w * t), jnp.sin(w * t)
    z = jnp.zeros_like(c)
    eta = jnp.stack([R * c, R * s, w * t + heading_offset])
    eta_dot = jnp.stack([-R * w * s, R * w * c, z + w])
    eta_ddot = jnp.stack([-R * w * w * c, -R * w * w * s, z])
    return eta, eta_dot, eta_ddot


def _lemniscate(t, cfg):
    # Gerono lemniscate x = R sin(wt), y = (R/2) sin(2wt); heading along the tangent.
    R, w = cfg.radius, cfg.omega
    s1, c1 = jnp.sin(w * t), jnp.cos(w * t)
    s2, c2 = jnp.sin(2 * w * t), jnp.cos(2 * w * t)
    x, y = R * s1, 0.5 * R * s2
    x1, y1 = R * w * c1, R * w * c2
    x2, y2 = -R * w**2 * s1, -2 * R * w**2 * s2
    x3, y3 = -R * w**3 * c1, -4 * R * w**3 * c2
    num, den = x1 * y2 - y1 * x2, x1 * x1 + y1 * y1
    num_dot, den_dot = x1 * y3 - y1 * x3, 2 * (x1 * x2 + y1 * y2)
    psi = jnp.arctan2(y1, x1)
    psi1 = num / den
    psi2 = (num_dot * den - num * den_dot) / (den * den)
    return jnp.stack([x, y, psi]), jnp.stack([x1, y1, psi1]), jnp.stack([x2, y2, psi2])


def _line(t, cfg):
    U, chi = cfg.line_speed, cfg.line_heading
    c, s = jnp.cos(chi), jnp.sin(chi)
    z = jnp.zeros_like(t * U)
    return jnp.stack([U * t * c, U * t * s, z + chi]), jnp.stack([z + U * c, z + U * s, z]), jnp.stack([z, z, z])


def reference(t, cfg: ReferenceConfig):
    """(eta_d, eta_d_dot, eta_d_ddot) at time t for the configured path; each has the components first."""
    if cfg.reference == "circle":
        return _circle(t, cfg, 0.0)
    if cfg.reference == "tangent-circle":
        return _circle(t, cfg, jnp.pi / 2)
    if cfg.reference == "lemniscate":
        return _lemniscate(t, cfg)
    if cfg.reference == "line":
        return _line(t, cfg)
    raise ValueError(f"reference must be one of {REFERENCES}, got {cfg.reference!r}")
