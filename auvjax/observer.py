"""Nonlinear disturbance observer (Chen, Ballance, Gawthrop and O'Reilly 2000) of the lumped disturbance in the
velocity dynamics, discretised at the control sample time.

The controller's model is M_hat nu_dot = tau - n_hat(nu) + d_l, n_hat(nu) = C_hat(nu) nu + D_hat(nu) nu, where the
lumped disturbance d_l collects the model error and the external d. Chen's observer d_hat = z + p(nu) with
p(nu) = l M_hat nu and z_dot = -l z - l (p(nu) + tau - n_hat(nu)) gives d_hat_dot = l (d_l - d_hat): a first-order
estimate of bandwidth l per axis. Sampled with a zero-order hold at T (gain g = 1 - exp(-l T), p = (g / T) M_hat nu):

    z_{k+1} = z_k - g (z_k + p(nu_k) + tau_k - n_hat(nu_k)),    d_hat_k = z_k + p(nu_k),

so d_hat_{k+1} = (1 - g) d_hat_k + g (M_hat (nu_{k+1} - nu_k) / T - tau_k + n_hat(nu_k)): the one-step inverse-model
estimate of d_l low-passed with the pole exp(-l T). A constant d_l is reached as exp(-l t) for an exact model. It
sees the measured nu, so sensor noise enters the estimate amplified by (g / T) M_hat: the bandwidth trades
disturbance rejection against noise.
"""
from __future__ import annotations

import jax.numpy as jnp

from auvjax.dynamics import AUVParams, column, hydro


def observer_gain(bandwidth, dt, like):
    """g = 1 - exp(-l T) per axis, shaped to broadcast against `like` (3, *batch)."""
    return -jnp.expm1(-column(bandwidth, like) * dt)


def injection(model: AUVParams, nu, gain, dt):
    """p(nu) = (g / T) M_hat nu."""
    return gain / dt * model.mass * nu


def estimate(model: AUVParams, z, nu, gain, dt):
    """The lumped-disturbance estimate d_hat = z + p(nu)."""
    return z + injection(model, nu, gain, dt)


def initial(model: AUVParams, nu, gain, dt):
    """The observer state whose estimate is zero at nu: z_0 = -p(nu_0)."""
    return -injection(model, nu, gain, dt)


def update(model: AUVParams, z, nu, tau, gain, dt):
    """z_{k+1} = z_k - g (z_k + p(nu_k) + tau_k - n_hat(nu_k)), with tau_k the thrust commanded over the sample."""
    return z - gain * (estimate(model, z, nu, gain, dt) + tau - hydro(model, nu))
