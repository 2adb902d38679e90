"""The sweep's ranking on synthetic member rows with known answers: per-setting mean, median and exact Student-t
CI over seeds, the per-seed difference to the best paired by seed (Welch where seeds are not shared), the
`indistinguishable_from_best` flag, and the log axes of the plot. Pure Python: no training, no device."""
import math

import numpy as np
import pytest

from auvjax import sweep
from auvjax.stats import welch_ci
from auvjax.sweep.ranking import REDUCTIONS, rank_settings

T2 = 4.302652729911275  # Student t, 0.975 quantile, 2 degrees of freedom
BEST = [0.5, 0.6, 0.7]  # the best setting's scores on seeds 0, 1, 2 (mean 0.6)


def _rows(scores_by_setting: dict, seeds=(0, 1, 2), lrl_div=None) -> list[dict]:
    """Member rows as `member_row` makes them, with only what ranking reads."""
    rows = []
    for setting, scores in scores_by_setting.items():
        for seed, value in zip(seeds, scores):
            rows.append({"member": len(rows), "setting": setting, "group": 0, "seed": seed, "score": value,
                         "L_diverged": 0, "LRL_diverged": (lrl_div or {}).get(setting, 0),
                         **{f"red_{k}_{a}": value for k in REDUCTIONS for a in ("x", "y", "psi")}})
    return rows


def _by_setting(ranked):
    return {s["setting"]: s for s in ranked}


def test_setting_mean_median_and_exact_t_interval():
    """Mistakes: the CI with the normal 1.96 instead of the t quantile at n - 1 dof, a population std (ddof=0),
    or the mean over members of all settings."""
    ranked = rank_settings(_rows({0: BEST, 1: [0.1, 0.2, 0.6]}))
    s = _by_setting(ranked)[0]
    half = T2 * np.std(BEST, ddof=1) / math.sqrt(3)  # = T2 * 0.1 / sqrt(3)
    assert s["score_mean"] == pytest.approx(0.6) and s["score_median"] == pytest.approx(0.6)
    assert s["score_ci95"] == pytest.approx(half, rel=1e-9)
    assert (s["score_low"], s["score_high"]) == pytest.approx((0.6 - half, 0.6 + half))
    assert _by_setting(ranked)[1]["score_median"] == pytest.approx(0.2)  # not the mean 0.3


def test_pairing_by_seed_separates_what_an_unpaired_interval_cannot():
    """Mistake: the difference to the best computed unpaired (from the two settings' own CIs): setting 1 is worse
    than the best on every seed by 0.05-0.1, which only the paired per-seed differences show."""
    ranked = rank_settings(_rows({0: BEST, 1: [0.4, 0.55, 0.6], 2: [0.45, 0.65, 0.68]}))
    s = _by_setting(ranked)
    assert [x["setting"] for x in ranked] == [0, 2, 1]
    diffs = np.array([-0.1, -0.05, -0.1])
    half = T2 * diffs.std(ddof=1) / math.sqrt(3)
    assert s[1]["diff_paired"] and s[1]["diff_n"] == 3
    assert s[1]["diff_mean"] == pytest.approx(diffs.mean()) and s[1]["diff_ci95"] == pytest.approx(half)
    assert s[1]["diff_high"] < 0 and s[1]["indistinguishable_from_best"] is False
    assert s[2]["diff_low"] < 0 < s[2]["diff_high"] and s[2]["indistinguishable_from_best"] is True
    assert s[0]["diff_mean"] == 0.0 and s[0]["indistinguishable_from_best"] is True  # the best against itself
    # The unpaired interval of setting 1's difference straddles 0 on the same numbers.
    mean, half_unpaired = welch_ci([0.4, 0.55, 0.6], BEST)
    assert mean - half_unpaired < 0 < mean + half_unpaired


def test_welch_interval_where_no_seeds_are_shared():
    """Mistakes: pairing scores of different seeds as if they were the same scenario draws, or the Welch dof
    replaced by n - 1."""
    a, b = [0.1, 0.3, 0.2, 0.4], [0.6, 0.5, 0.7]
    mean, half = welch_ci(a, b)
    va, vb = np.var(a, ddof=1) / 4, np.var(b, ddof=1) / 3
    dof = (va + vb) ** 2 / (va ** 2 / 3 + vb ** 2 / 2)
    assert dof == pytest.approx(4.95918, rel=1e-5)  # Welch-Satterthwaite, not 3 or 5
    from auvjax.stats import student_t_quantile
    assert mean == pytest.approx(-0.35) and half == pytest.approx(student_t_quantile(0.975, dof) * math.sqrt(va + vb))
    rows = _rows({0: b}, seeds=(10, 11, 12)) + _rows({1: a}, seeds=(0, 1, 2, 3))
    for i, r in enumerate(rows):
        r["member"] = i
    s = _by_setting(rank_settings(rows))[1]
    assert not s["diff_paired"] and s["diff_mean"] == pytest.approx(-0.35) and s["diff_ci95"] == pytest.approx(half)


def test_one_seed_gives_no_interval_and_no_verdict():
    """Mistake: a setting with one seed reported as distinguishable (or indistinguishable) from the best when no
    interval exists."""
    ranked = rank_settings(_rows({0: [0.5], 1: [0.2]}, seeds=(0,)))
    for s in ranked:
        assert s["score_ci95"] is None and s["score_low"] is None and s["indistinguishable_from_best"] is None


def test_extra_divergences_rank_first_and_undefined_scores_last():
    """Mistakes: sorting by score alone (the setting whose LRL diverges more would win), or an undefined score
    (None) compared as 0 and ranked above negative scores."""
    rows = _rows({0: [0.9, 0.9, 0.9], 1: [-0.2, -0.1, -0.3], 2: [0.3, None, 0.2], 3: BEST}, lrl_div={0: 1})
    best, ranked = sweep.select_best(rows)
    assert [s["setting"] for s in ranked] == [3, 1, 2, 0]
    assert best["setting"] == 3 and best["seed"] == 2  # the best setting's best seed
    s = _by_setting(ranked)
    assert s[2]["score_mean"] is None and s[2]["score_median"] is None
    assert s[2]["diff_n"] == 2 and s[2]["diff_paired"]  # the two seeds with a score still pair


def test_log_axes_for_log_uniform_fields_and_wide_positive_grids():
    """Mistakes: a log x axis for a uniform draw, or for a grid spanning less than 10x or holding 0."""
    spec = sweep.SweepSpec(grid={"actor_lr": [1e-3, 1e-2], "gamma": [0.9, 0.99], "xi": [0.0, 0.5],
                                 "q_weight": [(1.0, 1.0, 1.0), (1.0, 20.0, 1.0)]},
                           random={"critic_lr": sweep.Distribution("loguniform", 1e-4, 1e-2),
                                   "expl_noise": sweep.Distribution("uniform", 0.01, 0.5)},
                           static_grid={"batch_size": [16, 256]})
    assert spec.log_fields() == {"actor_lr", "q_weight", "critic_lr", "batch_size"}


def test_ratio_plot_draws_with_undefined_values():
    """Mistake: a None reduction (no steady window) or a non-positive ratio crashing the log-axis plot."""
    rows = _rows({0: BEST, 1: [0.2, None, 1.5]})
    for r in rows:
        r["actor_lr"] = 1e-3 * (1 + r["setting"])
    png = sweep.plot_ratio(rows, ["actor_lr"], {"actor_lr"}, 0, "mse")
    assert png.startswith(b"\x89PNG")
