"""experiments/peer_front.py without training: a point pooled over seeds, the goal's two comparisons and its
partial-run rule, the sbx points' names and the one-line errors. None of it needs sbx. Each test names the one-line
mistake it is there to catch."""
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import peer_front as pf  # noqa: E402


def _row(seed, mse, rate):
    return {"seed": seed, "mse": {"x": mse, "y": mse, "psi": mse}, "rate_over_oracle": {"x": rate, "y": rate,
                                                                                         "psi": rate}}


def test_point_is_the_median_over_seeds_with_the_geometric_interval():
    # catches the mean over seeds taken for the median (one bad seed moves the point) and an interval not around
    # the geometric mean
    p = pf.point_summary("default", [_row(1, 1.0, 2.0), _row(2, 2.0, 3.0), _row(3, 100.0, 50.0)])
    assert p["mse_median"]["x"] == 2.0 and p["control_rate_over_oracle"]["y"] == 3.0
    lo, hi = p["mse_ci95"]["psi"]
    assert lo < p["mse_geometric_mean"]["psi"] < hi and p["mse_geometric_mean"]["psi"] == pytest.approx(200 ** (1 / 3))
    assert p["seeds"] == [1, 2, 3]


def _point(setting, rate):
    return {"setting": setting, "control_rate_over_oracle": {"x": rate[0], "y": rate[1], "psi": rate[2]}}


def _ratio(low_x, low_y, low_psi=2.0):
    return {a: {"geometric_mean": 1.0, "ci95": [lo, 9.0]} for a, lo in zip(("x", "y", "psi"), (low_x, low_y, low_psi))}


def test_goal_wants_no_more_rate_on_every_axis_and_no_higher_mse_in_x_and_y():
    # catches the rate compared the wrong way (an auvjax point asking for more counted), psi's rate left out, the
    # MSE check on psi too (the goal is x and y) and the interval's upper bound used (every point would pass)
    sbx = [_point("default", (3.0, 3.0, 3.0))]
    cases = [((2.0, 2.0, 2.0), _ratio(0.9, 1.0), True),
             ((2.0, 2.0, 4.0), _ratio(0.9, 1.0), False),  # more rate in psi
             ((3.5, 2.0, 2.0), _ratio(0.9, 1.0), False),  # more rate in x
             ((2.0, 2.0, 2.0), _ratio(1.1, 0.9), False)]  # higher MSE in x beyond the interval
    for rate, ratio, met in cases:
        g = pf.goal([_point("a", rate)], sbx, {("a", "default"): ratio}, seeds=9)
        assert g["met"] is met and g["per_sbx_point"][0]["matched_by"] == (["a"] if met else [])


def test_fewer_than_nine_seeds_claims_no_goal():
    # catches a partial run (fewer seeds than the issue asks) reporting the goal as met
    g = pf.goal([_point("a", (1, 1, 1))], [_point("default", (3, 3, 3))], {("a", "default"): _ratio(0.5, 0.5)},
                seeds=8)
    assert g["met"] is None and g["partial"]


def test_sbx_points_are_named_by_their_rate_weight():
    # catches the default point (no penalty) shown as "rate_weight 0" instead of the default both fronts share
    assert pf.sbx_setting(0.0) == "default" and pf.sbx_setting(0.1) == "rate_weight 0.1"


@pytest.mark.parametrize("argv, flag", [(["--sbx-rate-weights", "0"], "--sbx-rate-weights"),
                                        (["--sbx-rate-weights", "0.1,0.1"], "--sbx-rate-weights"),
                                        (["--seeds", "1,1"], "--seeds"), (["--test-rollouts", "0"], "--test-rollouts")])
def test_bad_flags_exit_2_with_one_line(argv, flag, capsys):
    # catches a weight of 0 (a second default point) or a repeated one accepted
    with pytest.raises(SystemExit) as exc:
        pf.parse(argv)
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1 and flag in err
