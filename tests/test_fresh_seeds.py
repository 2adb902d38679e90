"""experiments/fresh_seeds.py: every row flies the run's own test scenarios, the baseline is the tuned DOB, the goal
reads the rates against the oracle's on those scenarios.

Each test names the one-line mistakes it exists to catch.
"""
import sys
from pathlib import Path

import pytest

from auvjax import files
from auvjax.train import run

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import fresh_seeds  # noqa: E402

pytestmark = pytest.mark.usefixtures("no_figures")

AXES = ("x", "y", "psi")


@pytest.fixture(scope="module")
def report(tiny_cfg, tmp_path_factory):
    """A tiny run (seed 7) and the script's JSON on it."""
    folder = tmp_path_factory.mktemp("fresh")
    run(tiny_cfg, folder / "run", seed=7, progress=False)
    assert fresh_seeds.main(["--run", str(folder / "run"), "--out", str(folder / "fresh")]) == 0
    return folder, files.read_json(folder / "fresh.json")


def test_rows_fly_the_runs_own_test_scenarios(report):
    """With nothing diverged, L and LRL over the kept scenarios are eval.json's L and LRL (the train CLI's test
    stream), and the goal's lost count is LRL's heading-lost plus diverged rollouts: catches LRL or L flown on
    another stream or key, another run's actor, and heading-lost rollouts left out of the count."""
    folder, res = report
    (r,) = res["runs"]
    ev = files.read_json(folder / "run" / "eval.json")
    assert r["seed"] == 7 and r["excluded"] == 0 and r["paired_n"] == ev["LRL"]["num_rollouts"]
    for name in ("L", "LRL"):
        for a in AXES:
            # the study's JSON keeps six significant digits (report.DIGITS): a half unit is 5e-6 relative
            assert r["rows"][name]["mse_median"][a] == pytest.approx(ev[name]["mse_median"][a], rel=1e-5)
            assert r["rows"][name]["control_rate"][a] == pytest.approx(ev[name]["control_rate"][a], rel=1e-5)
    assert r["rows"]["LRL"]["reduction_median"] == pytest.approx(ev["paired"]["reduction_median"], rel=1e-5)
    for name in ("L", "LRL"):
        assert r["rows"][name]["outcomes_all"] == ev[name]["outcomes"]
    assert r["goal"]["lost"] == ev["LRL"]["outcomes"]["diverged"] + ev["LRL"]["outcomes"]["heading_lost"]


def test_the_baseline_is_the_tuned_dob_and_the_goal_reads_the_oracle(report):
    """The dob row is not L (catches the DOB override dropped), and the goal's rate ratios are LRL's rate over the
    oracle's on the same scenarios (catches a ratio against L, or L's rate for LRL's)."""
    _, res = report
    (r,) = res["runs"]
    rows, goal = r["rows"], r["goal"]
    assert res["dob"]["controller"] == "dob" and res["dob"]["dob_bandwidth"] == [10.0, 10.0, 10.0]
    assert all(rows["dob"]["mse_median"][a] != rows["L"]["mse_median"][a] for a in AXES)
    for a in AXES:
        assert goal["rate_over_oracle"][a] == pytest.approx(rows["LRL"]["control_rate"][a]  # three roundings
                                                            / rows["oracle"]["control_rate"][a], rel=2e-5)
    assert goal["feasible"] == (goal["meets_bounds"] and goal["meets_reduction"])


def test_a_folder_without_a_run_is_one_line_and_exit_2(tmp_path, capsys):
    """Catches a traceback from deep inside the loader for a typo'd folder."""
    with pytest.raises(SystemExit) as err:
        fresh_seeds.main(["--run", str(tmp_path / "nothing"), "--out", str(tmp_path / "x")])
    assert err.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "--run" in lines[-1]
