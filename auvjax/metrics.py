"""Tracking metrics: per-rollout accumulators inside the scan, finalised into per-rollout metrics (batch last).

Aggregation over rollouts (means, CIs, quantiles, pairing) is `auvjax.stats`; the outcome of a rollout
(tracked, heading_lost, diverged) is `auvjax.outcomes`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from auvjax.dynamics import ssa

AXES = ("x", "y", "psi")
PER_AXIS = ("mse", "mse_steady", "rmse", "rmse_steady", "iae", "max_err")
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


def accum_init(dtype) -> Accum:
    """Empty accumulator."""
    z3, z = jnp.zeros(3, dtype), jnp.zeros((), dtype)
    return Accum(z3, z3, z3, z3, z, z, z, z, z, z, z)


def accumulate(acc: Accum, e, tau, saturated, in_steady, dt) -> Accum:
    """Add one sample's tracking error e (psi wrapped), applied tau and saturation flags (components first, batch
    last).

    The heading error is unwrapped by adding the wrapped change since the last sample, so a reference whose psi_d
    is itself wrapped (a tangent heading from atan2) never shows a false slip.
    """
    sq = e * e
    w = jnp.asarray(in_steady, e.dtype)
    unwrapped = acc.psi_unwrapped + ssa(e[2] - acc.psi_prev)
    return Accum(acc.sq + sq, acc.sq_steady + w * sq, acc.abs_err + jnp.abs(e) * dt,
                 jnp.maximum(acc.max_err, jnp.abs(e)), acc.energy + jnp.sum(tau * tau, axis=0) * dt,
                 acc.sat + jnp.sum(saturated.astype(e.dtype), axis=0), acc.n + 1, acc.n_steady + w,
                 e[2], unwrapped, jnp.maximum(acc.slip, jnp.abs(unwrapped)))


def finalize(acc: Accum) -> dict:
    """Per-rollout metrics from the sums (works on batched accumulators, batch on the last axis)."""
    mse = acc.sq / acc.n
    mse_steady = jnp.where(acc.n_steady > 0, acc.sq_steady / jnp.maximum(acc.n_steady, 1), jnp.nan)  # nan: no window
    return {"mse": mse, "mse_steady": mse_steady, "rmse": jnp.sqrt(mse), "rmse_steady": jnp.sqrt(mse_steady),
            "iae": acc.abs_err, "max_err": acc.max_err, "energy": acc.energy, "sat_frac": acc.sat / (3 * acc.n),
            "heading_slip": acc.slip}
