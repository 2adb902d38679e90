"""The outcome of a rollout, defined once: `tracked`, `heading_lost` or `diverged` (thresholds are SimConfig fields).

- diverged: the state went non-finite or left the bounds (|u|, |v| > nu_max, |r| > r_max, position error >
  err_max); the rollout is frozen from then on and never enters a mean.
- heading_lost: not diverged, but the heading slipped (the heading error, unwrapped sample to sample, exceeded
  heading_slip_max at some time: past pi the wrapped law pulls the vehicle on to the next full turn), or it was
  held off the reference (RMS heading error over the steady window above heading_rms_max: a settled offset or a
  limit cycle).
- tracked: everything else.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

OUTCOMES = ("tracked", "heading_lost", "diverged")
TRACKED, HEADING_LOST, DIVERGED = range(3)


def classify(per_rollout: dict, diverged, cfg) -> jnp.ndarray:
    """Outcome code per rollout (index into OUTCOMES) from the finalised metrics, the divergence flags and the
    thresholds of a `SimConfig` (traced fields, so a sweep may vary them)."""
    slipped = per_rollout["heading_slip"] > cfg.heading_slip_max
    rms = per_rollout["rmse_steady"][2]
    held_off = jnp.where(jnp.isnan(rms), False, rms > cfg.heading_rms_max)  # nan: no steady window
    return jnp.where(diverged, DIVERGED, jnp.where(slipped | held_off, HEADING_LOST, TRACKED)).astype(jnp.int32)


def count(outcome, subset=None) -> dict:
    """{"tracked": n, "heading_lost": n, "diverged": n} over the rollouts in `subset` (default all)."""
    outcome = np.asarray(outcome)
    if subset is not None:
        outcome = outcome[np.asarray(subset, bool)]
    return {name: int(np.sum(outcome == code)) for code, name in enumerate(OUTCOMES)}
