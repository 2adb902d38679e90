"""Selection on the validation stream: each member's score, each setting's mean and 95% CI over its seeds, the
best setting, and which settings cannot be told apart from it.

A member's score is the mean over x, y, psi of its paired median MSE reduction L -> LRL (whole horizon, or the
steady window with select='steady'). Settings rank by the fewest extra diverged LRL rollouts (beyond L's), then
the highest mean score over their seeds; the best member is the best setting's best seed. For every setting the
per-seed score differences to the best setting, paired by seed over the seeds both have, give a mean and an exact
Student-t 95% CI (`auvjax.stats.mean_ci`; Welch's unpaired CI where fewer than two seeds are shared). A setting
whose CI includes 0 is `indistinguishable_from_best`: its place in the ranking is noise. Where no CI exists
(a single seed, an undefined score) the flag is None: nothing says either way.
"""
from __future__ import annotations

import math

import numpy as np

from auvjax.metrics import AXES
from auvjax.outcomes import OUTCOMES
from auvjax.config import json_value
from auvjax.stats import mean_ci, welch_ci
from auvjax.sweep.members import Member

CONTROLLERS = ("L", "LRL")
LEVEL = 0.95  # of every confidence interval (auvjax.stats.mean_ci and welch_ci)
REDUCTIONS = ("mse", "steady", "median", "median_steady")  # the red_{kind}_{axis} columns, averaged per setting


def _axis_mean(per_axis: dict) -> float | None:
    vals = [per_axis[a] for a in AXES]
    return None if any(v is None for v in vals) else float(np.mean(vals))


def score(result: dict, select: str = "mse") -> float | None:
    """Mean over x, y, psi of the paired median MSE reduction (whole horizon, or steady with select='steady')."""
    pair = result["paired"]
    return _axis_mean((pair if select == "mse" else pair["steady"])["reduction_median"])


def member_row(m: Member, result: dict, train: dict, select: str) -> dict:
    """A flat record of one member (tuples as lists)."""
    row = {"member": m.index, "setting": m.setting, "group": m.group, "seed": m.seed}
    row.update({k: json_value(v) for k, v in m.values.items()})
    row["score"] = score(result, select)
    row["eval_stream"] = result["stream"]
    for ctrl in CONTROLLERS:
        for a in AXES:
            row[f"{ctrl}_mse_{a}"] = result[ctrl]["mse"][a]
        for a in AXES:
            row[f"{ctrl}_steady_{a}"] = result[ctrl]["mse_steady"][a]
        row.update({f"{ctrl}_{o}": result[ctrl]["outcomes"][o] for o in OUTCOMES})
        row.update({f"{ctrl}_control_rate_{a}": result[ctrl]["control_rate"][a] for a in AXES})
    row.update({f"LRL_saturation_{a}": result["LRL"]["saturation_fraction"][a] for a in AXES})
    pair = result["paired"]
    blocks = {"mse": result["reduction"]["mse"], "steady": result["reduction"]["mse_steady"],
              "median": pair["reduction_median"], "median_steady": pair["steady"]["reduction_median"]}
    for kind in REDUCTIONS:
        row.update({f"red_{kind}_{a}": blocks[kind][a] for a in AXES})
    row["paired_n"] = pair["n"]
    row["eval_rollouts"] = result["L"]["num_rollouts"]
    row.update(train)
    return row


def extra_diverged(row: dict) -> int:
    """Validation rollouts that diverged under LRL beyond those that diverged under L."""
    return max(0, row["LRL_diverged"] - row["L_diverged"])


def _interval(mean: float | None, half: float | None) -> tuple[float | None, float | None]:
    return (None, None) if mean is None or half is None else (mean - half, mean + half)


def difference(scores: dict, best: dict) -> dict:
    """A setting's score minus the best setting's, from per-seed scores {seed: score} (undefined ones left out):
    paired by seed over the shared seeds when there are two or more, else Welch's unpaired CI."""
    scores = {s: v for s, v in scores.items() if v is not None}
    best = {s: v for s, v in best.items() if v is not None}
    shared = sorted(set(scores) & set(best))
    if len(shared) >= 2:
        mean, half = mean_ci([scores[s] - best[s] for s in shared])
        n, paired = len(shared), True
    elif scores and best:
        mean, half = welch_ci(list(scores.values()), list(best.values()))
        n, paired = len(scores) + len(best), False
    else:
        mean, half, n, paired = None, None, 0, False
    low, high = _interval(mean, half)
    return {"diff_mean": mean, "diff_ci95": half, "diff_low": low, "diff_high": high, "diff_n": n,
            "diff_paired": paired, "indistinguishable_from_best": None if low is None else bool(low <= 0.0 <= high)}


def _setting(sid: int, rows: list[dict]) -> dict:
    """One setting's numbers over its seeds: score mean, 95% CI, median (None if any seed's score is undefined),
    mean extra divergences, mean reductions."""
    scores = [r["score"] for r in rows]
    defined = all(s is not None for s in scores)
    mean, half = mean_ci(scores) if defined else (None, None)
    low, high = _interval(mean, half)
    nan_none = lambda v: np.nan if v is None else v
    return {"setting": sid, "group": rows[0]["group"], "members": [r["member"] for r in rows],
            "seeds": [r["seed"] for r in rows], "extra_diverged": float(np.mean([extra_diverged(r) for r in rows])),
            "score_mean": mean, "score_ci95": half, "score_low": low, "score_high": high,
            "score_median": float(np.median(scores)) if defined else None,
            **{k: float(np.nanmean([nan_none(r[k]) for r in rows]))
               if any(r[k] is not None for r in rows) else None
               for k in [f"red_{kind}_{a}" for kind in REDUCTIONS for a in AXES]}}


def rank_settings(rows: list[dict]) -> list[dict]:
    """The settings ranked best first (fewest extra divergences, then highest mean score; an undefined score last),
    each with `rank`, its score statistics and its difference to the best (see `difference`)."""
    by_setting: dict[int, list[dict]] = {}
    for r in rows:
        by_setting.setdefault(r["setting"], []).append(r)
    ranked = [_setting(sid, rs) for sid, rs in by_setting.items()]
    ranked.sort(key=lambda s: (s["extra_diverged"], s["score_mean"] is None, -(s["score_mean"] or 0.0),
                               s["setting"]))
    per_seed = {sid: {r["seed"]: r["score"] for r in rs} for sid, rs in by_setting.items()}
    best = per_seed[ranked[0]["setting"]]
    for rank, s in enumerate(ranked, 1):
        s.update(rank=rank, **difference(per_seed[s["setting"]], best))
    return ranked


def select_best(rows: list[dict]) -> tuple[dict, list[dict]]:
    """(best member row, settings ranked best first): the best setting's member with the fewest extra divergences,
    then the highest score."""
    ranked = rank_settings(rows)
    first = set(ranked[0]["members"])
    value = lambda r: -math.inf if r["score"] is None else r["score"]
    best = max((r for r in rows if r["member"] in first), key=lambda r: (-extra_diverged(r), value(r)))
    return best, ranked
