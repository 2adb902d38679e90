"""The experiment scripts end to end at --tiny size: paper_table1.py, then robustness.py on its checkpoint, and
heading_bifurcation.py.

They run as subprocesses into tmp_path, with the default device split (the host's cores). XLA's CPU backend optimisation is turned down for them (the tiny programs
run in milliseconds; compiling them dominates), and they share the session's persistent compilation cache
(conftest.py), so a second run of this module takes a fraction of the first.
"""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from auvjax import sharding
from auvjax.evaluation import eval_sim
from auvjax.rollout import draw_batch
from auvjax.streams import stream_key
from auvjax.train import preset_config

pytestmark = pytest.mark.slow  # each study script end to end on tiny settings

ROOT = Path(__file__).resolve().parents[1]
AXES = ("x", "y", "psi")
SEEDS = [100, 101]  # fresh seeds, as the script defaults to


def _run(script: str, *args: str) -> str:
    # conftest.py has already set the fast-compile XLA_FLAGS in os.environ, which the script inherits
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / script), "--tiny", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc.stdout


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """Run both scripts once; returns the output folder and their stdout."""
    out = tmp_path_factory.mktemp("experiments")
    table = _run("paper_table1.py", "--seeds", ",".join(map(str, SEEDS)), "--eval-rollouts", "3", "--tune-rollouts", "2",
                 "--out", str(out))
    run_dir = min(out.glob("paper_seed*"))  # the first seed's folder that paper_table1.py writes
    robust = _run("robustness.py", "--run", str(run_dir), "--eval-rollouts", "3", "--out", str(out))
    return out, table, robust


def _strict_json(path: Path):
    def no_constants(name):
        raise AssertionError(f"{path.name} contains {name}")

    return json.loads(path.read_text(), parse_constant=no_constants)


def _assert_finite(obj, where="$"):
    """Every number finite; None allowed (undefined), NaN/inf never."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            _assert_finite(v, f"{where}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _assert_finite(v, f"{where}[{i}]")
    elif isinstance(obj, float):
        assert math.isfinite(obj), where


def _assert_axis_block(block: dict, allow_none: bool = False):
    assert set(block) == set(AXES)
    for a in AXES:
        v = block[a]
        assert (v is None and allow_none) or (isinstance(v, (int, float)) and math.isfinite(v)), (a, v)


def test_paper_table1_files_and_json(results):
    out, stdout, _ = results
    for name in ("paper_table1.md", "paper_table1.json", "fig3_trajectory.png", "fig4_errors.png", "forces.png",
                 "training_curves.png", "paper_seed100/checkpoint.msgpack", "paper_seed100/config.json"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    res = _strict_json(out / "paper_table1.json")
    _assert_finite(res)
    for key in ("settings", "config", "rows", "reduction_vs_L", "lrl_reduction_per_seed", "beats_paper", "paper",
                "retune", "td3_alone", "training", "wall_s", "seeds"):
        assert key in res, key
    assert res["seeds"] == SEEDS
    assert res["devices"] == sharding.host_cores()  # no --devices: the seeds split over all cores (padded)
    total = len(SEEDS) * res["eval_rollouts"]
    for name in ("L", "LRL", "oracle", "retuned"):  # the machine-read outcome blocks, pooled over seeds
        counts = res["outcomes"][name]
        assert set(counts) == {"tracked", "heading_lost", "diverged"} and sum(counts.values()) == total
        assert counts == res["rows"][name]["outcomes"]
        assert counts["diverged"] == res["rows"][name]["diverged"]
        _assert_axis_block(res["rows"][name]["pooled"]["mse_median"], allow_none=True)
    pair, stable = res["paired"], res["heading_stable"]
    assert pair["n"] + pair["excluded"] == total
    assert pair["n"] <= min(total - res["rows"][c]["diverged"] for c in ("L", "LRL", "oracle", "retuned"))
    _assert_axis_block(pair["reduction_median"], allow_none=True)
    assert pair["reduction_median"] == pair["vs_L"]["LRL"]["reduction_median"]
    assert set(pair["vs_L"]) == {"LRL", "oracle", "retuned"}
    # the heading-stable regime is the subset of scenarios L tracks
    assert stable["n"] <= min(pair["n"], res["outcomes"]["L"]["tracked"])
    assert stable["summaries"]["L"]["outcomes"]["heading_lost"] == 0
    assert len(res["paired_per_seed"]) == len(SEEDS)
    assert "validation" in res["retune"]["tune_key"] and res["streams"]["report"] == "test"
    assert set(res["rows"]) == {"L", "LRL", "oracle", "retuned", "td3_alone"}
    for name, row in res["rows"].items():
        for m in ("mse", "mse_steady"):
            _assert_axis_block(row[m], allow_none=name == "td3_alone")
            assert set(row[m + "_ci95"]) == set(AXES)
        assert len(row["per_seed"]) == (1 if name == "td3_alone" else len(SEEDS))
        assert 0 <= row["diverged"] <= row["num_rollouts"]
    assert res["rows"]["td3_alone"]["mse_ci95"]["x"] is None  # one seed: no CI, None rather than NaN
    for m in ("mse", "mse_steady"):
        assert set(res["reduction_vs_L"]["LRL"][m]) == set(AXES)
    assert res["paper"]["table1"]["L"] == {"x": 0.0053, "y": 0.0049, "psi": 0.0006}
    assert round(100 * res["paper"]["reduction"]["y"]) == 71
    st = res["settings"]
    for key in ("model_error", "disturbance", "dt", "episode_length_s", "eval_horizon_s", "steady_window_s",
                "actor_hidden", "critic_hidden", "gamma", "vector_steps", "updates", "num_envs", "observation"):
        assert key in st, key
    assert st["model_error"]["eps_mass"] == res["config"]["env"]["sim"]["plant"]["eps_mass"]
    assert {"k1", "kv"} <= set(res["retune"]["chosen"]) and len(res["retune"]["grid"]) >= 16
    chunks = res["config"]["num_chunks"]
    for k in ("reward", "mse_x", "mse_y", "mse_psi"):
        assert len(res["training"]["per_seed"][k]) == len(SEEDS) and len(res["training"]["per_seed"][k][0]) == chunks
    md = (out / "paper_table1.md").read_text()
    for text in ("0.0053", "0.0049", "0.0006", "0.0024", "0.0014", "0.0002", "oracle", "retuned", "TD3 alone",
                 "eps_mass", "gamma", "observation"):
        assert text in md, text
    assert "| L (nominal backstepping) |" in stdout and "wall time" in stdout
    assert "Headline: paired" in md and "heading-stable regime" in md


def test_robustness_files_and_json(results):
    out, _, stdout = results
    for name in ("robustness.md", "robustness.json", "robustness_disturbance.png", "robustness_model_error.png",
                 "robustness_references.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    res = _strict_json(out / "robustness.json")
    _assert_finite(res)
    assert res["devices"] == sharding.largest_divisor(res["eval_rollouts"], sharding.host_cores())
    g = res["grids"]
    assert len(res["model_error"]) == len(g["eps"]) + 2
    assert [r["error_mode"] for r in res["model_error"][-2:]] == ["plus", "minus"]
    assert len(res["disturbance"]) == len(g["amp_scales"]) * len(g["freqs"])
    assert [r["reference"] for r in res["reference"]] == g["references"]
    assert res["stream"] == "test" and res["key"] == f"stream_key({res['seed']}, 'test')"
    n = res["eval_rollouts"]
    for group in ("model_error", "disturbance", "reference"):
        for r in res[group]:
            pr = r["paired"]
            assert 0 <= pr["n"] <= n and pr["n"] + pr["excluded"] == n
            for m in ("mse", "mse_steady"):
                for k in ("q25", "median", "q75", "of_means"):
                    _assert_axis_block(pr[m][k], allow_none=True)
            for c in ("L", "LRL"):
                counts = r[c]["outcomes"]
                assert set(counts) == {"tracked", "heading_lost", "diverged"} and sum(counts.values()) == n
                assert counts["diverged"] == r[c]["diverged"]
            assert pr["n"] <= min(r[c]["num_rollouts"] - r[c]["diverged"] for c in ("L", "LRL"))
    assert isinstance(res["worse"], list)
    # the fixed-amplitude sinusoid at A = 1, f = 1 rad/s is the paper's d(t)
    assert res["checks"]["fixed_sinusoid_vs_paper"]["max_rel_diff"] < 1e-3
    md = (out / "robustness.md").read_text()
    assert "Where the compensator makes things worse" in md and "LRL worse than L" in stdout
    assert "stream_key(" in md and "n paired" in md


def test_heading_bifurcation(tmp_path):
    stdout = _run("heading_bifurcation.py", "--out", str(tmp_path))
    for name in ("heading_bifurcation.json", "heading_bifurcation.md", "heading_bifurcation.png"):
        assert (tmp_path / name).is_file() and (tmp_path / name).stat().st_size > 0, name
    res = _strict_json(tmp_path / "heading_bifurcation.json")
    _assert_finite(res)
    n = res["rollouts"]
    assert res["devices"] == sharding.largest_divisor(n, sharding.host_cores())  # the default split
    sim = eval_sim(preset_config("paper").env, res["horizon_s"])
    speed = sim.reference.radius * sim.reference.omega
    expected = -sim.plant.mass[2] * sim.controller.k1[2] * sim.controller.kv[2] / speed**2
    assert res["threshold"]["delta_kg"] == pytest.approx(expected, rel=1e-9) and expected == pytest.approx(-7.175)
    # the plants of the rollouts: draw_batch with the test-stream key the JSON names
    assert res["key"] == f"stream_key({res['seed']}, 'test')"
    mass = np.asarray(draw_batch(stream_key(res["seed"], "test"), sim, n)[0].plant.mass, np.float64)
    delta = (mass[1] - mass[0]) - (sim.plant.mass[1] - sim.plant.mass[0])
    assert res["per_rollout"]["delta_my_mx"][:4] == pytest.approx(delta[:4].tolist(), rel=1e-5)  # 6 digits kept
    assert len(res["per_rollout"]["outcome"]) == len(res["per_rollout"]["rmse_steady_psi"]) == n
    assert sum(res["outcomes"].values()) == n
    by_side = res["outcomes_by_side"]
    assert sum(by_side["past"].values()) + sum(by_side["within"].values()) == n
    assert sum(by_side["past"].values()) == round(res["share_past_threshold"]["empirical"] * n)
    assert by_side["within"]["diverged"] == 0  # the plants are the rollouts' own: none inside the threshold diverges
    # |threshold| < (M_y - M_x) eps: inside the flat part of the trapezoidal density of delta
    eps = sim.plant.eps_mass
    assert res["share_past_threshold"]["exact_uniform"] == pytest.approx(0.5 + expected / (2 * sim.plant.mass[1] * eps))
    assert "threshold" in stdout and "stream_key(" in (tmp_path / "heading_bifurcation.md").read_text()


def test_smoothness_study_chooses_on_validation(tmp_path):
    stdout = _run("smoothness.py", "--out", str(tmp_path), "--devices", "1")
    for name in ("smoothness.md", "smoothness.json", "smoothness_pareto.png", "smoothness_forces_before.png",
                 "smoothness_forces_after.png"):
        assert (tmp_path / name).is_file() and (tmp_path / name).stat().st_size > 0, name
    res = _strict_json(tmp_path / "smoothness.json")
    _assert_finite(res)
    assert res["select_stream"] == "validation" and res["report_stream"] == "test"
    methods = [s["method"] for s in res["settings"]]
    assert methods[0] == "none" and {"caps", "rate", "lowpass"} <= set(methods)

    def rank(v):  # the documented order, read off the validation blocks only
        return (v["feasible"], v["meets_reduction"], -v["lost"],
                sum(v["reduction_median"].values()) / 2 if v["feasible"] else -max(v["rate_over_oracle"].values()))

    best = max(res["settings"], key=lambda s: rank(s["validation"]))
    assert (best["method"], best["weight"]) == (res["chosen"]["method"], res["chosen"]["weight"])
    for s in res["settings"]:
        v = s["validation"]
        assert v["feasible"] == (v["meets_bounds"] and v["meets_reduction"])
        assert v["meets_bounds"] == all(v["rate_over_oracle"][a] <= 2.0 and v["saturation_fraction"][a] <= 0.05
                                        for a in AXES)
        lrl = s["test"]["all"]["LRL"]
        assert set(lrl["control_rate"]) == set(AXES)
        assert sum(lrl["outcomes"].values()) == len(res["seeds"]) * res["config"]["eval_rollouts"]
    base = res["settings"][0]["test"]["all"]
    assert all(base[c]["saturation_fraction"][a] == 0.0 for c in ("L", "oracle", "retuned") for a in AXES)
    assert "chosen on validation" in stdout
