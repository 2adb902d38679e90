"""experiments/peers/many.py (bench_peers --many) without training: the reached count, the per-hour arithmetic,
the goal at N = 32, the `many` merge into the time-to-quality JSON, the split over processes and cores and the
cold sweep command. None of it needs sbx. Each test names the one-line mistake it is there to catch."""
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

from peers import many  # noqa: E402


def _rows(flags):
    return [{"seed": 1000 + i, "reached": f} for i, f in enumerate(flags)]


def test_reached_counts_only_the_seeds_that_beat_the_paper():
    # catches counting every trained seed as reached (len(per_seed)) and the per-hour figure over trained runs
    e = many.many_entry(4, "sbx", 1800.0, _rows([True, False, True, False]))
    assert e["reached"] == 2 and e["reached_share"] == 0.5
    assert e["policies_per_hour"] == pytest.approx(4.0)  # 2 policies in half an hour
    assert e["trained_per_hour"] == pytest.approx(8.0)
    assert e["seeds"] == [1000, 1001, 1002, 1003]


def test_policies_per_hour_is_count_over_wall_seconds_times_3600():
    # catches per minute (x 60) instead of per hour, and the ratio upside down (wall_s / count)
    assert many.per_hour(3, 360.0) == pytest.approx(30.0)
    assert many.per_hour(0, 10.0) == 0.0


def _entry(n, lib, reached, wall):
    return many.many_entry(n, lib, wall, _rows([True] * reached + [False] * (n - reached)), split="-")


def test_goal_wants_ten_times_the_policies_per_hour_and_no_lower_share():
    # catches the share compared strictly (an equal share is no lower: met) and the ratio taken sbx / auvjax
    entries = [_entry(32, "auvjax", 16, 100.0), _entry(32, "sbx", 16, 1000.0), _entry(8, "sbx", 8, 1.0)]
    g = many.goal(entries)
    assert g["policies_per_hour_ratio"] == pytest.approx(10.0) and g["policies_per_hour_met"]
    assert g["reached_share_met"]
    g = many.goal([_entry(32, "auvjax", 15, 100.0), _entry(32, "sbx", 16, 1000.0)])
    assert not g["reached_share_met"] and not g["policies_per_hour_met"]
    assert many.goal([_entry(8, "auvjax", 1, 1.0), _entry(8, "sbx", 1, 1.0)]) is None


def test_merge_keeps_the_other_fields_and_entries():
    # catches the merge dropping the earlier entries of other N (many = entries) or the JSON's other fields
    old = {"per_seed": [1], "peers": {"sbx": {}}, "many": [_entry(8, "auvjax", 1, 5.0), _entry(32, "sbx", 2, 9.0)]}
    merged = many.merge_many(old, [_entry(32, "sbx", 3, 7.0), _entry(32, "auvjax", 4, 6.0)])
    assert merged["per_seed"] == [1] and merged["peers"] == {"sbx": {}}
    assert [(e["n"], e["library"], e["reached"]) for e in merged["many"]] == \
        [(8, "auvjax", 1), (32, "auvjax", 4), (32, "sbx", 3)]
    assert many.merge_many({"seeds": [5]}, [_entry(8, "sbx", 0, 1.0)])["seeds"] == [5]


def test_the_merged_file_keeps_its_provenance_and_each_entry_its_own(tmp_path):
    # catches the many run stamping its own commit over a file whose other fields earlier runs wrote
    earlier = {"commit": "abc", "dirty": False, "machine": {}, "versions": {}}
    entry = {**_entry(32, "sbx", 3, 7.0), "provenance": {"commit": "def"}}
    out = many.write_merged(tmp_path / "ttq.json", {"per_seed": [1], "provenance": earlier}, [entry])
    written = json.loads((tmp_path / "ttq.json").read_text())
    assert written["provenance"] == earlier == out["provenance"]
    assert written["many"][0]["provenance"] == {"commit": "def"} and written["many_goal"] is None


def test_seeds_dealt_to_no_more_workers_than_seeds_and_every_core_used():
    # catches one worker per core whatever N (an empty worker when N < cores) and a core left idle
    assert many.deal([1, 2, 3, 4, 5], 2) == [[1, 3, 5], [2, 4]]
    assert many.deal([7], 2) == [[7]]
    assert many.core_split([0, 1], 2) == [[0], [1]]
    assert many.core_split([0, 1, 2, 3], 2) == [[0, 1], [2, 3]]
    assert many.many_seeds(3) == [1000, 1001, 1002]


def test_worker_env_sizes_the_thread_pools_and_keeps_xla_flags():
    # catches XLA_FLAGS replaced (a user's flags lost) instead of appended to, and the thread count not passed on
    env = many.worker_env(1, {"XLA_FLAGS": "--xla_foo=1"})
    assert env["XLA_FLAGS"] == "--xla_foo=1 --xla_cpu_multi_thread_eigen=false"
    assert all(env[v] == "1" for v in many.THREAD_VARS)
    env = many.worker_env(2, {})
    assert env["OMP_NUM_THREADS"] == "2" and "XLA_FLAGS" not in env


def test_the_sweep_runs_cold_on_the_seeds():
    # catches the sweep left on the compilation cache (a warm run) or trained on other seeds
    cmd = many.sweep_command([1000, 1001], Path("/tmp/x"), None)
    assert cmd[cmd.index("--compile-cache") + 1] == "off"
    assert cmd[cmd.index("--seeds") + 1] == "1000,1001" and "--episodes" not in cmd
    one = many.sweep_command([1000], Path("/tmp/x"), None)  # a lone number is a count of seeds from 0
    assert one[one.index("--seeds") + 1] == "1" and one[one.index("--seed") + 1] == "1000"


def test_a_front_setting_reaches_the_sweep_and_the_sbx_reward():
    # catches peer_front's auvjax setting dropped from the sweep command (every point the default) and sbx's
    # rate weight left out of the worker's environment (every sbx point the default)
    cmd = many.sweep_command([1000], Path("/tmp/x"), None, ["--grid=caps_temporal=1"])
    assert "--grid=caps_temporal=1" in cmd
    from bench_peers import bench_config

    cfg = bench_config(1)
    assert many.worker_config(cfg, 0.1).env.rate_weight == 0.1 and cfg.env.rate_weight == 0.0
    assert many.worker_config(cfg, 0.1).td3 == cfg.td3


@pytest.mark.parametrize("text", ["0", "8,8", "x", "5000"])
def test_bad_many_is_one_line(text):
    # catches a count of 0 or a repeated N accepted (an empty or doubled run)
    with pytest.raises(Exception, match="distinct comma-separated counts 1 to 4096"):
        many.many_counts(text)
    assert many.many_counts("8,32") == [8, 32]
