"""`python -m auvjax.bench sim --quick` runs end to end and writes a complete, strict-JSON report."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from auvjax import bench

ROOT = Path(__file__).resolve().parents[1]


def _strict(text):
    def bad(token):
        raise ValueError(f"non-finite {token} in the report")
    return json.loads(text, parse_constant=bad)


def test_sim_quick_writes_report(tmp_path):
    out = tmp_path / "sim.json"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-m", "auvjax.bench", "sim", "--quick", "--devices", "2", "--out", str(out)],
                          cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    report = _strict(out.read_text())
    for key in ("benchmark", "quick", "plan", "environment", "config", "jax", "jax_devices", "numpy", "ratio",
                "ratio_devices", "agreement"):
        assert key in report, key
    assert report["benchmark"] == "sim" and report["quick"] is True
    assert report["config"]["start"] == "on-reference" and report["config"]["dt"] == 0.1
    assert report["config"]["dtype"] == "float32" and report["config"]["disturbance"]["disturbance"] == "paper"
    plan = report["plan"]
    for kind, sizes, steps in (("jax", plan["jax_n"], plan["jax_steps"]), ("numpy", plan["numpy_n"],
                                                                        plan["numpy_steps"])):
        rows = report[kind]
        assert [r["num_rollouts"] for r in rows] == sizes
        for r in rows:
            assert r["steps"] == steps and r["env_steps"] == r["num_rollouts"] * steps
            assert len(r["times_s"]) == plan["repeats"] and r["best_s"] == min(r["times_s"]) > 0
            assert r["env_steps_per_s"] == pytest.approx(r["env_steps"] / r["best_s"])
    common = sorted(set(plan["jax_n"]) & set(plan["numpy_n"]))
    assert common and sorted(int(n) for n in report["ratio"]) == common
    for n in common:
        j = next(r for r in report["jax"] if r["num_rollouts"] == n)["env_steps_per_s"]
        p = next(r for r in report["numpy"] if r["num_rollouts"] == n)["env_steps_per_s"]
        assert report["ratio"][str(n)] == pytest.approx(j / p)
    # the batch split over two CPU devices: every size that two divide, the same metrics as one device to rounding
    assert plan["devices"] == 2
    split = report["jax_devices"]
    assert [r["num_rollouts"] for r in split] == [n for n in plan["jax_n"] if n % 2 == 0] and split
    assert all(r["devices"] == 2 and isinstance(r["same_as_one_device"], bool) for r in split)
    assert all(0.0 <= r["max_rel_diff_to_one_device"] < 1e-5 for r in split)
    assert all(r["devices"] == 1 for r in report["jax"])
    for r in split:
        n = r["num_rollouts"]
        if n in plan["numpy_n"]:
            p = next(q for q in report["numpy"] if q["num_rollouts"] == n)["env_steps_per_s"]
            assert report["ratio_devices"][str(n)] == pytest.approx(r["env_steps_per_s"] / p)
    agree = report["agreement"]
    assert agree["max_abs_diff_eta"] < 1e-3 and agree["max_abs_diff_nu"] < 1e-3, agree
    assert not agree["diverged_jax"] and not agree["diverged_numpy"]
    # the table and the agreement line are printed
    assert "JAX/NumPy" in proc.stdout and "2 dev/NumPy" in proc.stdout and "max |d eta|" in proc.stdout


def test_bad_flags_exit_2(capsys):
    for argv in ([], ["sim", "--jax-n", "0"], ["sim", "--repeats", "1.5"], ["sim", "--devices", "0"], ["nope"]):
        with pytest.raises(SystemExit) as exc:
            bench.main(argv)
        assert exc.value.code == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, (argv, err)


def test_subcommands_are_a_registry(monkeypatch):
    assert "sim" in bench.COMMANDS
    seen = {}

    def add(p):
        p.add_argument("--level", type=int, default=1)

    def run(args):
        seen["level"] = args.level
        return 7

    monkeypatch.setitem(bench.COMMANDS, "dummy", bench.Command("a test command", add, run))
    assert bench.main(["dummy", "--level", "3"]) == 7 and seen == {"level": 3}


@pytest.mark.benchmark
def test_train_quick_writes_report(tmp_path):
    """Smoke test of `bench train --quick` (a benchmark: run with `pytest -m benchmark`)."""
    out = tmp_path / "train.json"
    proc = subprocess.run([sys.executable, "-m", "auvjax.bench", "train", "--quick", "--out", str(out)],
                          cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    report = _strict(out.read_text())
    assert report["default"]["updates_per_s"] > 0 and report["td3_256x256_batch256"]["flops_per_update"] > 0
    assert "reached_s" in report["time_to_quality"]
