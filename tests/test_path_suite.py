"""experiments/path_suite.py: which paths a run saw, and the suite end to end at --tiny size on two tiny runs (one
trained on the paper's circle, one on drawn mixed paths with the relative observation)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from auvjax.references import ReferenceConfig
from auvjax.train import preset_config, run

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import path_suite  # noqa: E402


def _suite_ref(name: str) -> ReferenceConfig:
    return ReferenceConfig().replace(**path_suite.SUITE[name][0])


def test_seen_follows_families_and_ranges():
    """Fails if `seen` ignores the ranges (a path faster than trained counted as seen), flips their comparison, or
    counts a family the run never trained on."""
    mix = ReferenceConfig(reference="mix", random_path=True)
    circle = ReferenceConfig()
    assert path_suite.seen(_suite_ref("circle"), mix) and path_suite.seen(_suite_ref("circle"), circle)
    assert path_suite.seen(_suite_ref("zigzag"), mix) and path_suite.seen(_suite_ref("line"), mix)
    for name in ("wide-fast-circle", "fast-line", "spiral", "lawnmower", "wander"):
        assert not path_suite.seen(_suite_ref(name), mix), name
    for name in path_suite.SUITE:
        assert path_suite.seen(_suite_ref(name), circle) == (name == "circle"), name
    held_out = [n for n in path_suite.SUITE if path_suite.SUITE[n][0]["reference"] not in mix.families.split("+")]
    assert len(held_out) >= 2  # the issue asks for at least two families never trained on


def test_classical_rows_are_dob_and_the_lead_where_thrusters_lag():
    """The classical designs take --dob's bandwidth and gain on every axis, the lead only where the plant lags and
    at its time constant (a lead on a lag-free plant, or at another time constant, is not the engineer's design)."""
    sim = preset_config("tiny").env.sim
    plain = path_suite.classical_sims(sim, (10.0, 4.0))
    assert list(plain) == ["dob"]
    ctl = plain["dob"].controller
    assert ctl.controller == "dob" and ctl.dob_bandwidth == (10.0,) * 3 and ctl.k1 == ctl.kv == (4.0,) * 3
    lagged = path_suite.classical_sims(sim.replace(plant=sim.plant.replace(thrust_lag=0.3)), (10.0, 4.0))
    assert list(lagged) == ["dob", "dob+lead"]
    assert lagged["dob+lead"].controller.actuator == "lead" and lagged["dob+lead"].controller.lag_hat == (0.3,) * 3


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    """Two tiny runs, then the suite on both; returns the JSON and stdout."""
    out = tmp_path_factory.mktemp("suite")
    tiny = preset_config("tiny")
    run(tiny, out / "circle", seed=808, progress=False)
    mixed = tiny.replace(env=tiny.env.replace(observation="relative", sim=tiny.env.sim.replace(
        reference=ReferenceConfig(reference="mix", random_path=True))))
    run(mixed, out / "mixed", seed=809, progress=False)
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "path_suite.py"), "--tiny", "--run",
                           str(out / "mixed"), "--run", str(out / "circle"), "--stream", "validation", "--out",
                           str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads((out / "path_suite.json").read_text()), proc.stdout, out


@pytest.mark.slow
def test_suite_json_carries_the_machine_read_names(suite):
    """Fails if a name the issue makes machine-read is missing or misplaced (paths.<name>.seen, paired.
    reduction_median per axis, outcomes of L and LRL), or the outcome counts do not cover every scenario."""
    res, stdout, out = suite
    assert set(res["paths"]) == set(path_suite.TINY_SUITE)
    for name, r in res["paths"].items():
        assert isinstance(r["seen"], bool)
        assert set(r["paired"]["reduction_median"]) == {"x", "y", "psi"}
        for c in ("L", "LRL"):
            assert set(r["outcomes"][c]) == {"tracked", "heading_lost", "diverged"}
            assert sum(r["outcomes"][c].values()) == res["eval_rollouts"]
    assert res["paths"]["circle"]["seen"] and not res["paths"]["lawnmower"]["seen"]
    for r in res["paths"].values():  # the classical row on the same scenarios (no lag in tiny: no dob+lead)
        (dob,) = r["classical"].values()
        assert list(r["classical"]) == ["dob"] and sum(dob["outcomes"].values()) == res["eval_rollouts"]
        assert set(dob["lrl_ratio"]) == {"x", "y", "psi"} and dob["n"] <= res["eval_rollouts"]
    # the circle-only run is recognised and compared with the headline on the circle's scenarios
    (versus,) = res["circle_vs_circle_only"]
    assert versus["against"].endswith("circle") and set(versus["median"]) == {"x", "y", "psi"}
    assert [r["run"] for r in res["runs"]] == [res["run"], versus["against"]]
    assert isinstance(res["goal"]["holds"], bool)
    assert (out / "path_suite.md").read_text().startswith("# Path suite") and "goal" in stdout


def test_run_without_checkpoint_is_one_line_and_exit_2(tmp_path, capsys):
    """Fails if a run folder without a checkpoint reaches JAX (a traceback) instead of one line and exit code 2."""
    with pytest.raises(SystemExit) as stop:
        path_suite.main(["--run", str(tmp_path), "--out", str(tmp_path)])
    assert stop.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "--run" in lines[0]


@pytest.mark.slow
def test_control_rate_split_on_a_trained_run(suite):
    """experiments/control_rate_split.py end to end on the tiny circle run. Fails if the applied rate exceeds the sum
    of the nominal law's and the compensator's (saturation only shrinks changes), if a trained compensator reports
    no rate of its own, or if the report loses a run or the oracle."""
    _, _, out = suite
    run_dir = str(out / "circle")
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "control_rate_split.py"), "--tiny", "--run",
                           run_dir, "--stream", "validation", "--out", str(out)], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    res = json.loads((out / "control_rate_split.json").read_text())
    (r,) = res["runs"].values()
    assert list(res["runs"]) == [run_dir] and r["key"] == "stream_key(808, 'validation')"
    lrl = r["LRL"]
    assert 0 < lrl["n"] <= r["rollouts"] and 0 < r["oracle"]["n"] <= r["rollouts"]
    for a in ("x", "y", "psi"):
        assert lrl["tau"][a] <= (lrl["nominal"][a] + lrl["compensator"][a]) * (1 + 1e-6)
        assert r["oracle"]["tau"][a] > 0
    assert any(lrl["compensator"][a] > 0 for a in ("x", "y", "psi"))
    assert (out / "control_rate_split.md").read_text().startswith("# Where the control rate comes from")
