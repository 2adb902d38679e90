"""Tracking metrics: per-rollout accumulators inside the scan, then mean and 95% CI over surviving rollouts."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

AXES = ("x", "y", "psi")
PER_AXIS = ("mse", "mse_steady", "rmse", "rmse_steady", "iae", "max_err")
SCALARS = ("energy", "sat_frac")


@struct.dataclass
class Accum:
    """Running sums for one rollout: squared, steady squared, absolute and max error per axis, energy, saturation."""

    sq: jax.Array
    sq_steady: jax.Array
    abs_err: jax.Array
    max_err: jax.Array
    energy: jax.Array
    sat: jax.Array
    n: jax.Array
    n_steady: jax.Array


def accum_init(dtype) -> Accum:
    """Empty accumulator."""
    z3, z = jnp.zeros(3, dtype), jnp.zeros((), dtype)
    return Accum(z3, z3, z3, z3, z, z, z, z)


def accumulate(acc: Accum, e, tau, saturated, in_steady, dt) -> Accum:
    """Add one sample's tracking error e, applied tau and saturation flags (components first, batch last)."""
    sq = e * e
    w = jnp.asarray(in_steady, e.dtype)
    return Accum(acc.sq + sq, acc.sq_steady + w * sq, acc.abs_err + jnp.abs(e) * dt,
                 jnp.maximum(acc.max_err, jnp.abs(e)), acc.energy + jnp.sum(tau * tau, axis=0) * dt,
                 acc.sat + jnp.sum(saturated.astype(e.dtype), axis=0), acc.n + 1, acc.n_steady + w)


def finalize(acc: Accum) -> dict:
    """Per-rollout metrics from the sums (works on batched accumulators, batch on the last axis)."""
    mse = acc.sq / acc.n
    mse_steady = jnp.where(acc.n_steady > 0, acc.sq_steady / jnp.maximum(acc.n_steady, 1), jnp.nan)  # nan: no window
    return {"mse": mse, "mse_steady": mse_steady, "rmse": jnp.sqrt(mse), "rmse_steady": jnp.sqrt(mse_steady),
            "iae": acc.abs_err, "max_err": acc.max_err, "energy": acc.energy, "sat_frac": acc.sat / (3 * acc.n)}


def t_quantile_975(dof: int) -> float:
    """Two-sided 95% Student-t quantile (Cornish-Fisher expansion; exact to ~1e-3 for dof >= 3)."""
    z = 1.959963984540054
    v = float(dof)
    return z + (z**3 + z) / (4 * v) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * v**2) \
        + (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / (384 * v**3)


def mean_ci(values: np.ndarray) -> tuple[float | None, float | None]:
    """Mean and 95% CI half-width of a 1-D sample (None where undefined; NaN entries, e.g. an empty steady window,
    are dropped)."""
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    n = values.size
    if n == 0:
        return None, None
    mean = float(values.mean())
    if n == 1:
        return mean, None
    return mean, float(t_quantile_975(n - 1) * values.std(ddof=1) / math.sqrt(n))


def summarize(per_rollout: dict, diverged) -> dict:
    """Aggregate per-rollout metrics (batch on the last axis) over rollouts that did not diverge.

    Returns {"mse": {"x", "y", "psi"}, "mse_ci95": {...}, ..., "energy": float, "energy_ci95": float,
    "diverged": int, "num_rollouts": int}; diverged rollouts never enter a mean.
    """
    diverged = np.asarray(diverged, bool)
    ok = ~diverged
    out: dict = {}
    for name in PER_AXIS:
        vals = np.asarray(per_rollout[name])[..., ok]
        stats = [mean_ci(vals[i]) for i in range(3)]
        out[name] = {a: s[0] for a, s in zip(AXES, stats)}
        out[name + "_ci95"] = {a: s[1] for a, s in zip(AXES, stats)}
    for name in SCALARS:
        out[name], out[name + "_ci95"] = mean_ci(np.asarray(per_rollout[name])[ok])
    out["diverged"] = int(diverged.sum())
    out["num_rollouts"] = int(diverged.size)
    return out
