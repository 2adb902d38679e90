"""The law's model of the thrusters' first-order lag, and the command that inverts it.

The plant's thrusters (`plant.plant_step`) deliver tau_a with T tau_a_dot = u - tau_a, u the saturated command held
over a sample of length T_s. Exactly, for a held u (a = exp(-T_s / T), phi = (T / T_s) (1 - a)):

    tau_a(k+1) = a tau_a(k) + (1 - a) u_k,        mean of tau_a over the sample = phi tau_a(k) + (1 - phi) u_k.

The law keeps tau_hat, the same recursion with its own time constant T_hat (`--lag-hat`) driven by the commands it
sent; the disturbance observer then sees the sample mean of tau_hat instead of the command, so the lag no longer
enters its estimate as a disturbance. Given the law's output tau_k (what it would command without a lag), the
thrusters are sent the lead command

    u_k = tau_k + T_hat tau_dot_k,      tau_dot_k = b tau_dot_{k-1} + (1 - b) (tau_k - tau_{k-1}) / T_s,

with b = exp(-T_s / T_f) the derivative's low-pass (`--lead-filter` T_f; 0: the raw backward difference),
tau_{-1} = 0 and tau_dot_{-1} = 0 (the thrusters start at rest: the first command leads the first output's step). lead is the continuous-time inverse of the lag: u = tau + T tau_dot delivers tau_a = tau exactly (for
T_hat = T, the exact rate and matching initial thrust); sampled, its backward difference lags by half a sample.
The sampled exact inverse (u_k making the sample mean of tau_hat equal tau_k) was tried and not kept: its
recursion has the pole a - (1 - a) phi / (1 - phi) = -0.85 at T = 0.2 s, T_s = 0.1 s, a ringing mode that with the
disturbance observer turns into chattering (docs/decisions.md). Arrays are (3,) or (3, *batch); T_hat and T_f may
be traced.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from auvjax.dynamics import column

ACTUATORS = ("none", "lead")


@struct.dataclass
class ActuatorState:
    """The law's actuator model: estimated delivered thrust tau_hat, the law's previous output and its filtered
    rate."""

    tau_hat: jax.Array
    tau_law: jax.Array
    tau_dot: jax.Array


def initial(like) -> ActuatorState:
    """Thrusters at rest: the plant starts with tau_a = 0, as if the law's previous output were 0."""
    zeros = jnp.zeros_like(like)
    return ActuatorState(zeros, zeros, zeros)


def lag_factors(lag_hat, dt, like):
    """(a, phi) of the lag model per axis: a = exp(-T_s / T_hat), phi = (T_hat / T_s)(1 - a); both 0 for T_hat = 0."""
    lag = column(lag_hat, like) * jnp.ones_like(like)
    safe = jnp.where(lag > 0, lag, 1.0)
    a = jnp.where(lag > 0, jnp.exp(-dt / safe), 0.0)
    phi = jnp.where(lag > 0, safe / dt * -jnp.expm1(-dt / safe), 0.0)
    return a, phi


def lead(state: ActuatorState, tau, lag_hat, lead_filter, dt) -> tuple[jax.Array, ActuatorState]:
    """The lead command for the law's output `tau` and the model state carrying tau as the previous output (tau_hat
    is advanced by `advance` once the command is known)."""
    filt = column(lead_filter, tau) * jnp.ones_like(tau)
    b = jnp.where(filt > 0, jnp.exp(-dt / jnp.where(filt > 0, filt, 1.0)), 0.0)
    tau_dot = b * state.tau_dot + (1 - b) * (tau - state.tau_law) / dt
    return tau + column(lag_hat, tau) * tau_dot, state.replace(tau_law=tau, tau_dot=tau_dot)


def advance(state: ActuatorState, u, lag_hat, dt) -> tuple[ActuatorState, jax.Array]:
    """The model after one sample of the saturated command u, and the sample mean of its thrust (the observer's tau)."""
    a, phi = lag_factors(lag_hat, dt, u)
    return state.replace(tau_hat=a * state.tau_hat + (1 - a) * u), phi * state.tau_hat + (1 - phi) * u
