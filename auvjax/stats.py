"""Statistics over rollouts: exact Student-t CIs, medians and quartiles, outcome counts, paired comparisons; and
over seeds: the exact sign test and the geometric mean of ratios.

Everything here runs on the host on per-rollout metrics (NumPy, batch on the last axis), as returned by
`auvjax.rollout.make_rollout`. A diverged rollout never enters a mean or a quantile; a paired comparison leaves
out, for every controller, each scenario that diverged under any of them.
"""
from __future__ import annotations

import math

import numpy as np

from auvjax import outcomes
from auvjax.metrics import AXES, PER_AXIS, SCALARS

ROBUST = ("mse", "mse_steady")  # the metrics that get median and quartiles beside their mean


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the incomplete beta function (modified Lentz)."""
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 1000):
        for aa in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                   -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1.0 + aa * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + aa / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < 1e-16:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """The regularised incomplete beta function I_x(a, b)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _betacf(a, b, x) / a
    return 1.0 - math.exp(log_front) * _betacf(b, a, 1.0 - x) / b


def student_t_cdf(t: float, dof: float) -> float:
    """P(T <= t) for Student's t with `dof` degrees of freedom."""
    tail = 0.5 * betainc(0.5 * dof, 0.5, dof / (dof + t * t))
    return 1.0 - tail if t >= 0 else tail


def student_t_quantile(p: float, dof: float) -> float:
    """The p-quantile of Student's t (bisection on the exact CDF, to float precision), any dof > 0."""
    if not (0.0 < p < 1.0) or dof <= 0:
        raise ValueError(f"need 0 < p < 1 and dof > 0, got p={p}, dof={dof}")
    if p < 0.5:
        return -student_t_quantile(1.0 - p, dof)
    lo, hi = 0.0, 1.0
    while student_t_cdf(hi, dof) < p:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        lo, hi = (mid, hi) if student_t_cdf(mid, dof) < p else (lo, mid)
    return 0.5 * (lo + hi)


def _finite(values) -> np.ndarray:
    values = np.asarray(values, np.float64)
    return values[np.isfinite(values)]


def mean_ci(values) -> tuple[float | None, float | None]:
    """Mean and 95% CI half-width (exact Student t) of a 1-D sample; NaN entries (an empty steady window) are
    dropped; None where undefined."""
    values = _finite(values)
    n = values.size
    if n == 0:
        return None, None
    mean = float(values.mean())
    if n == 1:
        return mean, None
    return mean, float(student_t_quantile(0.975, n - 1) * values.std(ddof=1) / math.sqrt(n))


def welch_ci(a, b) -> tuple[float, float | None]:
    """mean(a) - mean(b) and the half-width of its 95% Welch (unpaired, unequal variances) Student-t CI; None
    where a side has fewer than two values."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    diff = float(a.mean() - b.mean())
    if a.size < 2 or b.size < 2:
        return diff, None
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    if va + vb == 0.0:
        return diff, 0.0
    dof = (va + vb) ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
    return diff, float(student_t_quantile(0.975, dof) * math.sqrt(va + vb))


def sign_test(values, null: float = 1.0) -> tuple[int, int, float | None]:
    """(values above `null`, values below it, exact two-sided sign-test p-value); ties and NaN are dropped, p is
    None when nothing is left."""
    values = _finite(values)
    above, below = int((values > null).sum()), int((values < null).sum())
    n = above + below
    if n == 0:
        return above, below, None
    tail = sum(math.comb(n, k) for k in range(min(above, below) + 1)) / 2.0 ** n
    return above, below, min(1.0, 2.0 * tail)


def geometric_mean_ci(ratios) -> tuple[float | None, float | None, float | None]:
    """Geometric mean of positive ratios and its 95% interval (exact Student t on the logs, mapped back); NaN
    dropped, None where undefined."""
    ratios = _finite(ratios)
    if ratios.size and ratios.min() <= 0:
        raise ValueError("geometric_mean_ci needs positive ratios")
    mean, half = mean_ci(np.log(ratios))
    if mean is None:
        return None, None, None
    if half is None:
        return math.exp(mean), None, None
    return math.exp(mean), math.exp(mean - half), math.exp(mean + half)


def quartiles(values) -> tuple[float | None, float | None, float | None]:
    """(25%, 50%, 75%) quantiles of a 1-D sample (NaN dropped; None where empty)."""
    values = _finite(values)
    if values.size == 0:
        return None, None, None
    return tuple(float(q) for q in np.quantile(values, (0.25, 0.5, 0.75)))


def _per_axis(fn, values) -> list:
    return [fn(values[i]) for i in range(3)]


def _means(out: dict, per_rollout: dict, names, keep) -> None:
    """Add name and name_ci95 per axis (mean and 95% CI half-width) for the per-axis `names` over `keep`."""
    for name in names:
        stats = _per_axis(mean_ci, np.asarray(per_rollout[name])[..., keep])
        out[name] = {a: s[0] for a, s in zip(AXES, stats)}
        out[name + "_ci95"] = {a: s[1] for a, s in zip(AXES, stats)}


def _robust(out: dict, per_rollout: dict, keep) -> None:
    """Add name_median, name_q25, name_q75 per axis for the ROBUST metrics over the rollouts in `keep`."""
    for name in ROBUST:
        qs = _per_axis(quartiles, np.asarray(per_rollout[name])[..., keep])
        for j, suffix in ((1, "median"), (0, "q25"), (2, "q75")):
            out[f"{name}_{suffix}"] = {a: q[j] for a, q in zip(AXES, qs)}


def summarize(per_rollout: dict, diverged, subset=None) -> dict:
    """Aggregate per-rollout metrics (batch on the last axis) over the rollouts in `subset` (default all).

    Means with 95% CIs (`mse`, `mse_ci95`, ...) and medians with quartiles (`mse_median`, `mse_q25`, `mse_q75`,
    the same for `mse_steady`) are over the non-diverged rollouts; `tracked` holds the same MSE statistics over
    the `tracked` rollouts only; `outcomes` counts all three outcomes. Diverged rollouts never enter a statistic.
    """
    diverged = np.asarray(diverged, bool)
    considered = np.ones_like(diverged) if subset is None else np.asarray(subset, bool)
    outcome = np.asarray(per_rollout["outcome"])
    ok = considered & ~diverged
    out: dict = {}
    _means(out, per_rollout, PER_AXIS, ok)
    _robust(out, per_rollout, ok)
    for name in SCALARS:
        out[name], out[name + "_ci95"] = mean_ci(np.asarray(per_rollout[name])[ok])
    tracked_set = considered & (outcome == outcomes.TRACKED)
    tracked: dict = {"n": int(tracked_set.sum())}
    _means(tracked, per_rollout, ROBUST, tracked_set)
    _robust(tracked, per_rollout, tracked_set)
    out["tracked"] = tracked
    out["outcomes"] = outcomes.count(outcome, considered)
    out["diverged"] = int((diverged & considered).sum())
    out["num_rollouts"] = int(considered.sum())
    return out


def ratio_stats(base: dict, other: dict, keep) -> dict:
    """Per-rollout MSE ratios other/base over the rollouts in `keep`: quartiles, `reduction_median`
    (1 - median ratio) and `reduction_of_means` (1 - mean(other) / mean(base)), per axis; whole horizon at the top
    level, the steady window under `steady`."""
    def block(name):
        b, o = np.asarray(base[name], np.float64)[..., keep], np.asarray(other[name], np.float64)[..., keep]
        ratio = np.where(b > 0, o / np.where(b > 0, b, 1.0), np.nan)
        qs = _per_axis(quartiles, ratio)
        of_means = [(np.nanmean(o[i]), np.nanmean(b[i])) if np.isfinite(b[i]).any() else (np.nan, np.nan)
                    for i in range(3)]
        return {"ratio": {k: {a: q[j] for a, q in zip(AXES, qs)} for j, k in enumerate(("q25", "median", "q75"))},
                "reduction_median": {a: None if q[1] is None else 1.0 - q[1] for a, q in zip(AXES, qs)},
                "reduction_of_means": {a: (1.0 - mo / mb) if np.isfinite(mb) and mb > 0 else None
                                       for a, (mo, mb) in zip(AXES, of_means)}}

    with np.errstate(invalid="ignore", divide="ignore"):
        return {**block("mse"), "steady": block("mse_steady")}


def paired(runs: dict, base: str, subset=None) -> dict:
    """Compare controllers on the same scenarios: `runs` maps a name to its (per_rollout, diverged).

    A scenario that diverged under ANY controller (or lies outside `subset`) is left out for all of them. Returns
    `n` (scenarios kept), `excluded` (dropped for divergence), `summaries` (each controller's `summarize` over the
    kept scenarios) and `vs_base` (`ratio_stats` of every other controller against `base`).
    """
    divs = [np.asarray(d, bool) for _, d in runs.values()]
    considered = np.ones_like(divs[0]) if subset is None else np.asarray(subset, bool)
    keep = considered & ~np.logical_or.reduce(divs)
    per_base = runs[base][0]
    return {"n": int(keep.sum()), "excluded": int(considered.sum() - keep.sum()), "base": base,
            "summaries": {name: summarize(per, div, keep) for name, (per, div) in runs.items()},
            "vs_base": {name: ratio_stats(per_base, per, keep) for name, (per, _) in runs.items() if name != base}}
