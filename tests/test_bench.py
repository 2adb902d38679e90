"""`python -m auvjax.bench sim --quick` writes a complete, strict-JSON report; `bench train`'s time to quality stops
on the validation stream, reports the test stream, and writes the required strict JSON."""
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from auvjax import bench, cli, config, files
from auvjax import report as reports
from auvjax.bench import train as bench_train
from auvjax.evaluation import compare
from auvjax.metrics import AXES
from auvjax.streams import stream_key
from auvjax.train import preset_config
from auvjax.trainer import make_trainer

ROOT = Path(__file__).resolve().parents[1]


def _strict(text):
    def bad(token):
        raise ValueError(f"non-finite {token} in the report")
    return json.loads(text, parse_constant=bad)


@pytest.mark.slow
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
    for argv in ([], ["sim", "--jax-n", "0"], ["sim", "--repeats", "1.5"], ["sim", "--devices", "0"], ["nope"],
                 ["train", "--seeds", "100,101"], ["train", "--seeds", "100,100,101"], ["train", "--seeds", "1,x,3"],
                 ["train", "--seeds", "-1,2,3"], ["train", "--seeds", ",".join(map(str, range(65)))],
                 ["train", "--validation-rollouts", "0"], ["train", "--test-rollouts", "2.5"]):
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
    out, ttq = tmp_path / "train.json", tmp_path / "ttq.json"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-m", "auvjax.bench", "train", "--quick", "--out", str(out),
                           "--ttq-out", str(ttq)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    report = _strict(out.read_text())
    assert report["default"]["updates_per_s"] > 0 and report["td3_256x256_batch256"]["flops_per_update"] > 0
    assert set(report["default"]["compiled_programs"]) <= {"trainer-init", "trainer-chunk"}
    assert ("compiled trainer-" in proc.stdout) == bool(report["default"]["compiled_programs"])
    standalone = _strict(ttq.read_text())
    assert standalone["seeds"] == report["time_to_quality"]["seeds"] == list(bench.TTQ_SEEDS)
    for row in standalone["per_seed"]:  # cold and warm time to quality, each from a fresh process
        assert row["cold_s"] == row["train_s"] > 0 and row["warm_s"] > 0 and row["warm_chunk"] == row["chunk"]
    assert standalone["warm_compile_s"] > 0 and "warm_s" in standalone["cold_warm"]
    # the cold run compiled both programs, the warm one loaded both whole from the executable cache
    assert sorted(standalone["compiled_programs"]) == ["trainer-chunk", "trainer-init"]
    assert standalone["warm_compiled_programs"] == []
    assert standalone["stop_stream"] == "validation" and "--ttq-out" in standalone["command"]
    assert all(f"seed {seed}:" in proc.stdout for seed in bench.TTQ_SEEDS) and "median" in proc.stdout


# --- time to quality ----------------------------------------------------------------------------------------------

N_EVAL = 8  # the same count on both streams, so only the key tells validation and test apart


@pytest.fixture(scope="module")
def ttq():
    """time_to_quality on the tiny preset (3 chunks, a steady window) with a spy for the stop rule: seed 100 stops
    at its first chunk, seeds 101 and 102 never do. Returns (cfg, block, the stop rule's calls)."""
    cfg = config.apply_updates(preset_config("tiny").replace(episodes=3, num_chunks=3), {("env", "sim", "steady_t0"): 1.0})
    calls = []

    def spy(paired, base, learned):
        calls.append((paired, base, learned))
        return len(calls) == 1

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(bench_train, "beats_paper", spy)
        block = bench.time_to_quality(cfg, [100, 101, 102], N_EVAL, N_EVAL)
    return cfg, block, calls


@pytest.mark.slow
def test_stops_on_validation_and_reports_test(ttq):
    """The stop rule is given the validation stream's comparison and the reported numbers are the test stream's,
    at the stop chunk's parameters (catches: stopping on the test key, reporting the validation numbers, or
    reporting the last chunk's parameters instead of the stop chunk's)."""
    cfg, block, calls = ttq
    assert len(calls) == 1 + 2 * cfg.num_chunks  # once per chunk, and no chunk after the stop
    row = block["per_seed"][0]
    assert row["seed"] == 100 and row["chunk"] == 0 and len(row["validation_history"]) == 1
    assert row["reached_s"] == row["train_s"] == row["validation_history"][0]["train_s"] > block["compile_s"] > 0
    trainer = make_trainer(cfg)
    state = jax.jit(trainer.init)(stream_key(100, "train"), cfg)
    state, _ = jax.jit(trainer.chunk)(state, cfg)
    assert int(state.step) == row["vector_steps"] == cfg.chunk_steps
    params = state.agent.actor_params
    val, test = (compare(cfg.env, cfg.td3, params, stream_key(100, s), N_EVAL, cfg.eval_horizon)
                 for s in ("validation", "test"))
    val_red, test_red = (c["paired"]["steady"]["reduction_of_means"] for c in (val, test))
    paired, base, learned = calls[0]
    assert paired["steady"]["reduction_of_means"] == pytest.approx(val_red, rel=1e-5)
    assert base["outcomes"] == val["L"]["outcomes"] and learned["outcomes"] == val["LRL"]["outcomes"]
    assert row["validation_history"][0]["reduction_of_means"] == pytest.approx(val_red, rel=1e-5)
    assert row["test_reduction"] == pytest.approx(test_red, rel=1e-5)
    assert row["test_reduction_median"] == pytest.approx(test["paired"]["steady"]["reduction_median"], rel=1e-5)
    assert row["test_outcomes"] == {"L": test["L"]["outcomes"], "LRL": test["LRL"]["outcomes"]}
    assert all(v is not None for v in (*val_red.values(), *test_red.values()))
    assert test_red != pytest.approx(val_red, rel=1e-3)  # the streams differ, so the checks above tell them apart
    for row in block["per_seed"][1:]:  # never reached: the test numbers after the last chunk
        assert row["reached_s"] is None and row["chunk"] == cfg.num_chunks - 1
        assert row["vector_steps"] == cfg.total_steps and len(row["validation_history"]) == cfg.num_chunks
        assert not any(h["passed"] for h in row["validation_history"])
    summary = block["summary"]
    assert summary["seeds_reached"] == 1 and summary["seeds"] == 3
    assert summary["median_reached_s"] is None  # two of three never reached: the median is not reached


@pytest.mark.slow
def test_ttq_json_names_and_strict(ttq, tmp_path):
    """The standalone JSON has the machine-read names, stops on validation, has >= 3 seeds and is strict JSON with
    any non-finite number written as null (catches renamed fields, a missing seed, NaN or Infinity tokens)."""
    _, block, _ = ttq
    json.dumps(block, allow_nan=False)  # the train.json block is finite as it is
    doc = bench.time_to_quality_report({**block, "compile_s": float("nan")}, bench.environment(), "cmd --ttq-out x")
    data = _strict(bench.write_json(tmp_path / "sub" / "ttq.json", doc).read_text())
    for name in ("seeds", "stop_stream", "report_stream", "criterion", "per_seed", "summary", "eval_rollouts",
                 "environment", "command"):
        assert name in data, name
    assert data["stop_stream"] == "validation" and data["report_stream"] == "test"
    assert len(data["seeds"]) >= 3 and [r["seed"] for r in data["per_seed"]] == data["seeds"]
    assert data["eval_rollouts"] == {"validation": N_EVAL, "test": N_EVAL}
    assert "validation" in data["criterion"] and "cpu_model" in data["environment"]
    assert data["compile_s"] is None and data["command"] == "cmd --ttq-out x"
    assert {"median_reached_s", "seeds_reached"} <= set(data["summary"])
    for row in data["per_seed"]:
        for name in ("seed", "reached_s", "chunk", "vector_steps", "test_reduction", "test_reduction_median",
                     "test_outcomes", "validation_history"):
            assert name in row, name
        assert set(row["test_reduction"]) == set(row["test_reduction_median"]) == set(AXES)
        assert set(row["test_outcomes"]) == {"L", "LRL"}
        assert set(row["test_outcomes"]["LRL"]) == {"tracked", "heading_lost", "diverged"}
        for h in row["validation_history"]:
            assert {"train_s", "reduction_of_means", "outcomes"} <= set(h) and set(h["outcomes"]) == {"L", "LRL"}


def _outcomes(diverged=0, heading_lost=0, n=16):
    return {"outcomes": {"tracked": n - diverged - heading_lost, "heading_lost": heading_lost, "diverged": diverged}}


def _paired(steady, whole=None):
    return {"reduction_of_means": whole or steady, "steady": {"reduction_of_means": steady}}


def test_beats_paper_rule():
    """Every axis of the steady window must beat the paper, and LRL may lose no more rollouts (diverged plus
    heading_lost) than L (catches `any` for `all`, >= for >, the whole-horizon window, a dropped outcome check)."""
    above = {a: v + 0.01 for a, v in bench.PAPER_REDUCTION.items()}
    assert bench.beats_paper(_paired(above), _outcomes(), _outcomes())
    for a in AXES:
        for bad in (bench.PAPER_REDUCTION[a] - 0.01, bench.PAPER_REDUCTION[a], None):
            assert not bench.beats_paper(_paired({**above, a: bad}), _outcomes(), _outcomes()), (a, bad)
    below = {a: v - 0.2 for a, v in bench.PAPER_REDUCTION.items()}
    assert not bench.beats_paper(_paired(below, whole=above), _outcomes(), _outcomes())  # steady window only
    assert not bench.beats_paper(_paired(above), _outcomes(), _outcomes(heading_lost=1))
    assert not bench.beats_paper(_paired(above), _outcomes(diverged=1), _outcomes(diverged=1, heading_lost=1))
    assert not bench.beats_paper(_paired(above), _outcomes(heading_lost=2), _outcomes(diverged=3))
    assert bench.beats_paper(_paired(above), _outcomes(diverged=1, heading_lost=1), _outcomes(heading_lost=2))
    assert bench.beats_paper(_paired(above), _outcomes(heading_lost=3), _outcomes(diverged=1))


def test_seeds_flag():
    """--seeds takes a comma list (spaces allowed) and defaults to 100,101,102."""
    parser = cli.ArgumentParser()
    bench.add_train_arguments(parser)
    assert parser.parse_args([]).seeds == [100, 101, 102]
    assert parser.parse_args(["--seeds", "5, 6,7"]).seeds == [5, 6, 7]


def test_ttq_json_keeps_the_peer_benchmarks_part(tmp_path):
    """Rewriting the time-to-quality JSON keeps the `peers` object bench_peers.py wrote into it, replaces the rest,
    and writes no `peers` where there was none or the old file does not parse (catches `bench train` dropping
    the peer figures, and keeping its own stale rows)."""
    path = tmp_path / "ttq.json"
    assert bench.write_time_to_quality(path, {"per_seed": [1]}) is False and "peers" not in _strict(path.read_text())
    files.write_json(path, {"per_seed": [0], "stale": True, "peers": {"sbx": {"per_seed": [{"seed": 500}]}}})
    assert bench.write_time_to_quality(path, {"per_seed": [2]}) is True
    written = _strict(path.read_text())
    assert "commit" in written[reports.KEY]  # every results file records where it came from
    assert reports.unstamped(written) == {"per_seed": [2], "peers": {"sbx": {"per_seed": [{"seed": 500}]}}}
    path.write_text("{not json")
    assert bench.write_time_to_quality(path, {"per_seed": [3]}) is False
    assert reports.unstamped(_strict(path.read_text())) == {"per_seed": [3]}
