"""The seed-level statistics (`auvjax.stats.sign_test`, `geometric_mean_ci`) and `experiments/pool_peers.py`, on
synthetic reports made from a committed one: no training, no peers extra."""
import copy
import math
import sys
from pathlib import Path

import pytest

from auvjax import files
from auvjax import report as reports
from auvjax.stats import geometric_mean_ci, sign_test, student_t_quantile

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import pool_peers  # noqa: E402

TEMPLATE = ROOT / "experiments/results/bench_peers_setups/sbx_setup_seeds916.json"
POOLED = ROOT / "experiments/results/bench_peers_pooled"


def test_sign_test_is_exact_and_two_sided():
    """7 of 9 above: p = 2 (C(9,0) + C(9,1) + C(9,2)) / 2^9; ties dropped. Catches a one-sided p, a tail that stops
    short of min(above, below), and ties counted as a side."""
    assert sign_test([1.5] * 7 + [0.5] * 2) == (7, 2, pytest.approx(2 * (1 + 9 + 36) / 512))
    assert sign_test([0.5] * 7 + [1.5] * 2)[2] == pytest.approx(2 * 46 / 512)
    assert sign_test([2.0] * 10) == (10, 0, pytest.approx(2 / 1024))
    assert sign_test([1.0, 1.0, 2.0, float("nan")]) == (1, 0, 1.0)
    assert sign_test([1.0]) == (0, 0, None)


def test_geometric_mean_ci_is_the_t_interval_of_the_logs():
    """[2, 0.5] has geometric mean 1 (its arithmetic mean is 1.25) and the interval exp(+-t_0.975,1 * s / sqrt 2).
    Catches the arithmetic mean, a normal quantile for Student t, and an interval not mapped back."""
    gm, lo, hi = geometric_mean_ci([2.0, 0.5])
    half = student_t_quantile(0.975, 1) * math.log(2.0) * math.sqrt(2) / math.sqrt(2)
    assert gm == pytest.approx(1.0)
    assert (lo, hi) == (pytest.approx(math.exp(-half)), pytest.approx(math.exp(half)))
    assert geometric_mean_ci([1.5] * 4) == (pytest.approx(1.5), pytest.approx(1.5), pytest.approx(1.5))
    assert geometric_mean_ci([3.0]) == (pytest.approx(3.0), None, None)
    with pytest.raises(ValueError):
        geometric_mean_ci([1.0, 0.0])


def _report(seeds, x_medians, lib="auvjax"):
    """The template report with `lib`'s pairing cut to `seeds`, whose median x ratios are `x_medians` (the
    quartiles set far away, so reading a quartile for the median shows)."""
    report = copy.deepcopy(files.read_json(TEMPLATE))
    entry = report[pool_peers.pair_key(lib)]["per_seed"][0]
    rows = []
    for seed, x in zip(seeds, x_medians):
        row = copy.deepcopy(entry)
        row["seed"] = seed
        for metric in pool_peers.METRICS:
            row[metric]["median"]["x"] = x
            row[metric]["q25"]["x"], row[metric]["q75"]["x"] = x / 100, x * 100
        rows.append(row)
    report[pool_peers.pair_key(lib)]["per_seed"] = rows
    for block in report["libraries"].values():
        block["per_seed"] = [{**copy.deepcopy(block["per_seed"][0]), "seed": seed} for seed in seeds]
    report["seeds"] = list(seeds)
    return report


def _run(tmp_path, reports, capsys):
    paths = []
    for i, report in enumerate(reports):
        paths.append(str(tmp_path / f"r{i}.json"))
        files.write_json(paths[-1], report)
    try:
        code = pool_peers.main([*paths, "--out", str(tmp_path / "pooled")])
    except SystemExit as exit_:
        code = exit_.code
    err = capsys.readouterr().err
    return code, err, (files.read_json(tmp_path / "pooled.json") if code == 0 else None)


def test_pools_seeds_across_reports(tmp_path, capsys):
    """Seeds of two reports are pooled per pairing on their median ratios, an identical rerun of a seed counted once,
    and a report that predates a config field (critic_loss) still pools with one that has it at its default.
    Catches a quartile read as the median, a rerun counted twice, and configs compared as stored."""
    older = _report([1, 2], [2.0, 2.0])
    del older["config"]["td3"]["critic_loss"]
    code, err, out = _run(tmp_path, [older, _report([2, 3], [2.0, 0.5])], capsys)
    assert code == 0, err
    block = out["pairings"]["auvjax"]
    assert block["seeds"] == [1, 2, 3]
    x = block["across_seeds"]["ratio"]["x"]
    assert (x["above_1"], x["below_1"], x["median"]) == (2, 1, 2.0)
    assert x["geometric_mean"] == pytest.approx(2.0 ** (1 / 3))
    assert x["sign_test_p"] == pytest.approx(1.0)
    assert block["across_seeds"]["steady_ratio"]["x"]["geometric_mean"] == pytest.approx(2.0 ** (1 / 3))
    assert "auvjax-set" in out["pairings"]  # the template's variant pairing, pooled beside
    assert (tmp_path / "pooled.md").read_text().count("| 3 | 256 (0) | 0.5 |") == 1
    assert {lib: b["across_seeds"]["seeds"] for lib, b in out["control_effort"].items()} == \
        {"auvjax": 3, "auvjax-set": 3, "sbx": 3}


def test_control_effort_row_checks_every_axis_against_the_oracle():
    """A seed is within issue 12's bounds when, on every axis, LRL's rate is at most 2x the oracle's and its
    saturation at most 0.05. Catches the rate not divided by the oracle's, and `any` axis for every axis."""
    def entry(psi_rate, sat_y):
        control = {"LRL": {"control_rate": {"x": 1.0, "y": 1.0, "psi": psi_rate},
                           "saturation_fraction": {"x": 0.0, "y": sat_y, "psi": 0.0}},
                   "oracle": {"control_rate": {"x": 1.0, "y": 1.0, "psi": 1.5}}}
        return {"seed": 1, "final": {"control": control}}

    row = pool_peers.effort_row(entry(2.9, 0.04), "a.json")
    assert row["rate_over_oracle"]["psi"] == pytest.approx(2.9 / 1.5) and row["within_bounds"]
    assert not pool_peers.effort_row(entry(3.1, 0.04), "a.json")["within_bounds"]
    assert not pool_peers.effort_row(entry(2.9, 0.06), "a.json")["within_bounds"]


@pytest.mark.parametrize("change, needle", [
    (lambda r: r["hyperparameters"]["sbx"].update(grad_clip_global_norm=None), "sbx.grad_clip_global_norm"),
    (lambda r: r["config"]["td3"].update(critic_loss="half"), "auvjax.td3.critic_loss"),
    (lambda r: r["auvjax_set"]["config"]["td3"].update(actor_lr=1e-3), "auvjax-set.td3.actor_lr"),
    (lambda r: r["budget"].update(episodes=50), "budget.episodes"),
    (lambda r: r["versions"].update(jax="0.0.1"), "versions.jax"),
])
def test_refuses_reports_of_another_setup(tmp_path, capsys, change, needle):
    """A report of another setup (sbx's clip, auvjax's or the variant's config, the budget, a library version) is
    one line naming the first differing field, exit 2. Catches a setup left out of the comparison."""
    other = _report([2], [1.0])
    change(other)
    code, err, _ = _run(tmp_path, [_report([1], [1.0]), other], capsys)
    assert code == 2 and needle in err and len(err.strip().splitlines()) == 1


def test_refuses_a_seed_that_differs_between_reports(tmp_path, capsys):
    """The same seed with another result is not a rerun: exit 2, one line. Catches keeping whichever came first."""
    code, err, _ = _run(tmp_path, [_report([1], [1.0]), _report([1], [1.1])], capsys)
    assert code == 2 and "seed 1" in err


def test_committed_pooled_reports_regenerate():
    """The committed pooled reports come out of their own commands byte for byte (their inputs are committed), all but
    the provenance block (commit and machine of the run that wrote them): the JSON is compared without it and the
    Markdown is made with the committed block. Catches a committed table edited by hand or left behind by a change
    to the statistics."""
    committed = sorted(POOLED.glob("*.json"))
    assert committed
    for path in committed:
        saved = files.read_json(path)
        argv = saved["command"].split()[2:]
        inputs = argv[:argv.index("--out")]
        again = pool_peers.pooled(inputs, [pool_peers.read_report(str(ROOT / p)) for p in inputs], saved["command"])
        assert files.dumps(again) == files.dumps(reports.unstamped(saved))
        stamped = {**again, **({reports.KEY: saved[reports.KEY]} if reports.KEY in saved else {})}
        assert pool_peers.markdown(stamped) == path.with_suffix(".md").read_text()
