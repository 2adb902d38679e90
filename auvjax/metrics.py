"""Tracking and control-quality metrics: per-rollout accumulators inside the scan, finalised into per-rollout
metrics (batch last).

Control quality, per axis, of the applied tau: the control rate mean |tau_k - tau_{k-1}| / T, its total variation
sum |tau_k - tau_{k-1}|, the fraction of its power above a cutoff frequency (a second-order Butterworth high-pass
run inside the scan, against the variance of tau), and the peak |tau|; and of the compensator: the saturation
fraction, the share of samples with |a| > SATURATED_ACTION on that axis (0 without a compensator).

Aggregation over rollouts (means, CIs, quantiles, pairing) is `auvjax.stats`; the outcome of a rollout
(tracked, heading_lost, diverged) is `auvjax.outcomes`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from auvjax.dynamics import ssa

AXES = ("x", "y", "psi")
PER_AXIS = ("mse", "mse_steady", "rmse", "rmse_steady", "iae", "max_err", "control_rate", "total_variation",
            "hf_fraction", "peak_tau", "saturation_fraction")
SATURATED_ACTION = 0.99  # |a| above this counts as the compensator saturating
SCALARS = ("energy", "sat_frac")


@struct.dataclass
class Accum:
    """Running sums for one rollout: squared, steady squared, absolute and max error per axis, energy, saturation,
    and the heading error unwrapped sample to sample (its largest magnitude is the heading slip)."""

    sq: jax.Array
    sq_steady: jax.Array
    abs_err: jax.Array
    max_err: jax.Array
    energy: jax.Array
    sat: jax.Array
    n: jax.Array
    n_steady: jax.Array
    psi_prev: jax.Array
    psi_unwrapped: jax.Array
    slip: jax.Array
    tau_prev: jax.Array
    tv: jax.Array
    hp_in: jax.Array
    hp_out: jax.Array
    hp_power: jax.Array
    tau_sum: jax.Array
    tau_sq: jax.Array
    peak: jax.Array
    comp_sat: jax.Array


def accum_init(dtype) -> Accum:
    """Empty accumulator."""
    z3, z = jnp.zeros(3, dtype), jnp.zeros((), dtype)
    z32 = jnp.zeros((3, 2), dtype)
    return Accum(z3, z3, z3, z3, z, z, z, z, z, z, z, z3, z3, z32, z32, z3, z3, z3, z3, z3)


def highpass(cutoff, dt) -> tuple:
    """Coefficients (b0, b1, b2, a1, a2) of the second-order Butterworth high-pass at `cutoff` [rad/s] for sample
    time dt (bilinear transform, prewarped so the -3 dB point is exactly at `cutoff`)."""
    k = jnp.tan(0.5 * jnp.asarray(cutoff) * dt)
    norm = 1.0 / (1.0 + jnp.sqrt(2.0) * k + k * k)
    return norm, -2.0 * norm, norm, 2.0 * (k * k - 1.0) * norm, (1.0 - jnp.sqrt(2.0) * k + k * k) * norm


def accumulate(acc: Accum, e, tau, saturated, action, in_steady, dt, hp) -> Accum:
    """Add one sample's tracking error e (psi wrapped), applied tau, thrust-saturation flags and the compensator's
    normalised action (components first, batch last); `hp` is `highpass(cutoff, dt)`.

    The heading error is unwrapped by adding the wrapped change since the last sample, so a reference whose psi_d
    is itself wrapped (a tangent heading from atan2) never shows a false slip. The high-pass starts as if tau had
    been constant before the first sample, so the start is no step.
    """
    sq = e * e
    w = jnp.asarray(in_steady, e.dtype)
    unwrapped = acc.psi_unwrapped + ssa(e[2] - acc.psi_prev)
    first = acc.n == 0
    tau_prev = jnp.where(first, tau, acc.tau_prev)
    hp_in = jnp.where(first, tau[:, None], acc.hp_in)  # (x_{k-1}, x_{k-2}) per axis
    b0, b1, b2, a1, a2 = (jnp.asarray(c, e.dtype) for c in hp)
    y = b0 * tau + b1 * hp_in[:, 0] + b2 * hp_in[:, 1] - a1 * acc.hp_out[:, 0] - a2 * acc.hp_out[:, 1]
    return Accum(acc.sq + sq, acc.sq_steady + w * sq, acc.abs_err + jnp.abs(e) * dt,
                 jnp.maximum(acc.max_err, jnp.abs(e)), acc.energy + jnp.sum(tau * tau, axis=0) * dt,
                 acc.sat + jnp.sum(saturated.astype(e.dtype), axis=0), acc.n + 1, acc.n_steady + w,
                 e[2], unwrapped, jnp.maximum(acc.slip, jnp.abs(unwrapped)),
                 tau, acc.tv + jnp.abs(tau - tau_prev), jnp.stack([tau, hp_in[:, 0]], axis=1),
                 jnp.stack([y, acc.hp_out[:, 0]], axis=1), acc.hp_power + y * y, acc.tau_sum + tau,
                 acc.tau_sq + tau * tau, jnp.maximum(acc.peak, jnp.abs(tau)),
                 acc.comp_sat + (jnp.abs(action) > SATURATED_ACTION).astype(e.dtype))


def finalize(acc: Accum, dt) -> dict:
    """Per-rollout metrics from the sums (works on batched accumulators, batch on the last axis)."""
    mse = acc.sq / acc.n
    mse_steady = jnp.where(acc.n_steady > 0, acc.sq_steady / jnp.maximum(acc.n_steady, 1), jnp.nan)  # nan: no window
    variance_sum = jnp.maximum(acc.tau_sq - acc.tau_sum * acc.tau_sum / acc.n, 0.0)
    hf = jnp.where(variance_sum > 0, acc.hp_power / jnp.where(variance_sum > 0, variance_sum, 1.0), 0.0)
    return {"mse": mse, "mse_steady": mse_steady, "rmse": jnp.sqrt(mse), "rmse_steady": jnp.sqrt(mse_steady),
            "iae": acc.abs_err, "max_err": acc.max_err, "energy": acc.energy, "sat_frac": acc.sat / (3 * acc.n),
            "heading_slip": acc.slip, "control_rate": acc.tv / (jnp.maximum(acc.n - 1, 1) * dt),
            "total_variation": acc.tv, "hf_fraction": jnp.minimum(hf, 1.0), "peak_tau": acc.peak,
            "saturation_fraction": acc.comp_sat / acc.n}
