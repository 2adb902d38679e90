"""Peer benchmark reports pooled over seeds: is auvjax's final tracking worse than sbx's, seed by seed?

    python experiments/pool_peers.py REPORT.json [REPORT.json ...] --out OUT

Each REPORT is a JSON of `experiments/bench_peers.py`. For every seed it holds the median, over the seed's test
scenarios, of the per-rollout MSE ratio auvjax / sbx of the two final policies (and auvjax-set / sbx where
`--auvjax-set` ran). A seed is one trained policy per library, so the seeds are the replicates: the rollouts of one
seed share its policies, and a pooled rollout median (what each report prints) cannot say whether a difference
would come back on other seeds. Here, per pairing and axis, over the seeds of all the reports given:
- the seeds above 1 (auvjax worse) and below, and the exact two-sided sign test of "as likely above as below";
- the geometric mean of the per-seed median ratios with its 95% interval (exact Student t on the logs);
- the median over seeds and the range.
Both for the MSE of the whole horizon (`ratio`) and of the steady window (`steady_ratio`). Beside it, what each
library's final policies ask of the thrusters, seed by seed (issue 12's measures: the control rate over the
oracle's on the same scenarios, the saturation fraction), since a lower error bought with chatter is no gain.

Only reports of one setup pool: the same preset, budget, evaluation and library versions and the same sbx
arguments (its clip, its episode clock) in every report, and per pairing the same auvjax config (a field a report
predates is read at its default, which reproduces the older program). A seed in two reports must agree there to
the digit (a rerun) and is counted once. Anything else is one line naming the argument, and exit code 2. Writes
OUT.json and OUT.md; nothing is trained or evaluated.
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from bench_peers import VARIANT, output_paths, pair_key  # noqa: E402
from peers.report import rate_over_oracle  # noqa: E402
from smoothness import GOAL_RATE, GOAL_SATURATION  # noqa: E402

from auvjax import cli, files  # noqa: E402
from auvjax import report as reports  # noqa: E402
from auvjax.config import config_from_dict, config_to_dict  # noqa: E402
from auvjax.metrics import AXES  # noqa: E402
from auvjax.stats import geometric_mean_ci, sign_test  # noqa: E402
from auvjax.trainer import TrainConfig  # noqa: E402

PROG = "python experiments/pool_peers.py"
SHARED = ("preset", "budget", "eval_rollouts", "eval_horizon_s", "steady_t0_s", "versions")  # what every report shares
PAIRINGS = ("auvjax", VARIANT)
METRICS = ("ratio", "steady_ratio")


def read_report(path: str) -> dict:
    """One bench_peers report (strict JSON); a missing, malformed or foreign file is one line and exit 2."""
    try:
        report = files.read_json(path)
    except files.FileFormatError as err:
        cli.fail(PROG, f"argument REPORT: {err}")
    if not isinstance(report, dict) or report.get("benchmark") != "bench_peers":
        cli.fail(PROG, f"argument REPORT: {path} is not a report of experiments/bench_peers.py")
    return report


def auvjax_side(report: dict, lib: str) -> dict:
    """The config `lib` trained with in `report`, every field present (those the report predates at their
    default)."""
    stored = report["config"] if lib == "auvjax" else report["auvjax_set"]["config"]
    return config_to_dict(config_from_dict(TrainConfig(), stored))


def shared_setup(report: dict) -> dict:
    """What every report of a pool must share: the benchmark's preset, budget, evaluation and versions, and sbx's
    arguments."""
    return {**{k: report[k] for k in SHARED}, "sbx": report["hyperparameters"]["sbx"]}


def first_difference(a, b, where: str = "") -> str:
    """The dotted path of the first entry where two JSON values differ ('' when equal)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in list(a) + [k for k in b if k not in a]:
            if k not in a or k not in b:
                return f"{where}{k}"
            inner = first_difference(a[k], b[k], f"{where}{k}.")
            if inner:
                return inner
        return ""
    return "" if a == b else where.rstrip(".") or "(the value)"


def seed_row(entry: dict, source: str) -> dict:
    """One seed of a pairing: its scenarios and the median per-rollout ratio per axis, whole and steady."""
    return {"seed": entry["seed"], "source": source, "n": entry["n"], "excluded": entry["excluded"],
            **{m: {a: entry[m]["median"][a] for a in AXES} for m in METRICS}}


def effort_row(entry: dict, source: str) -> dict:
    """One library's final policy on one seed's test scenarios: LRL's control rate over the oracle's and its
    saturation fraction per axis, and whether both are within issue 12's bounds on every axis."""
    c = entry["final"]["control"]
    over, sat = rate_over_oracle(c), c["LRL"]["saturation_fraction"]
    within = all(over[a] is not None and over[a] <= GOAL_RATE and sat[a] <= GOAL_SATURATION for a in AXES)
    return {"seed": entry["seed"], "source": source, "rate_over_oracle": over, "saturation": sat,
            "within_bounds": within}


def add_row(rows: dict, row: dict, what: str) -> None:
    """`row` into `rows` by seed; a seed seen before must be an identical rerun (else one line, exit 2)."""
    seen = rows.get(row["seed"])
    if seen is None:
        rows[row["seed"]] = row
    elif {**seen, "source": row["source"]} != row:
        cli.fail(PROG, f"argument REPORT: seed {row['seed']} of {what} differs between {seen['source']} and "
                       f"{row['source']}; a seed may repeat only as an identical rerun")


def collect(paths: list[str], reports: list[dict]) -> tuple[dict, dict]:
    """Per pairing found: its config, the variant's fields, sources and one row per seed; per library of those
    pairings and sbx: one control effort row per seed (checked as the docstring says)."""
    out: dict = {}
    effort: dict = {}
    for path, report in zip(paths, reports):
        diff = first_difference(shared_setup(reports[0]), shared_setup(report))
        if diff:
            cli.fail(PROG, f"argument REPORT: {path} differs from {paths[0]} in {diff}; pool the reports of one "
                           f"setup only")
        paired = [lib for lib in PAIRINGS if pair_key(lib) in report]
        for lib in paired:
            here = auvjax_side(report, lib)
            if lib not in out:
                fields = report["auvjax_set"]["fields"] if lib == VARIANT else None
                out[lib] = {"config": here, "fields": fields, "first": path, "sources": [], "rows": {}}
            pool = out[lib]
            diff = first_difference(pool["config"], here, f"{lib}.")
            if diff:
                cli.fail(PROG, f"argument REPORT: {path} differs from {pool['first']} in {diff} ({lib} / sbx); "
                               f"pool the reports of one setup only")
            pool["sources"].append(path)
            for entry in report[pair_key(lib)]["per_seed"]:
                add_row(pool["rows"], seed_row(entry, path), f"{lib} / sbx")
        for name in dict.fromkeys(n for lib in paired for n in (lib, "sbx")):  # each library once
            for entry in report["libraries"][name]["per_seed"]:
                add_row(effort.setdefault(name, {}), effort_row(entry, path), f"{name}'s control effort")
    if not out:
        cli.fail(PROG, "argument REPORT: no report holds a pairing against sbx (train auvjax and sbx together)")
    return out, effort


def across_seeds(rows: list[dict]) -> dict:
    """Per metric and axis: seeds above / below 1, the sign test, the geometric mean and its interval, the median
    and the range of the per-seed medians."""
    out: dict = {}
    for m in METRICS:
        out[m] = {}
        for a in AXES:
            values = [r[m][a] for r in rows if r[m][a] is not None]
            above, below, p = sign_test(values)
            gm, lo, hi = geometric_mean_ci(values)
            some = bool(values)
            out[m][a] = {"seeds": len(values), "above_1": above, "below_1": below, "sign_test_p": p,
                         "geometric_mean": gm, "ci95": [lo, hi], "median": float(np.median(values)) if some else None,
                         "min": min(values) if some else None, "max": max(values) if some else None}
    return out


def effort_across_seeds(rows: list[dict]) -> dict:
    """Per axis the median and the largest rate over the oracle's and saturation over seeds, and the seeds within
    issue 12's bounds."""
    spread = lambda name, a: {"median": float(np.median([r[name][a] for r in rows])),
                              "max": max(r[name][a] for r in rows)}
    return {"rate_over_oracle": {a: spread("rate_over_oracle", a) for a in AXES},
            "saturation": {a: spread("saturation", a) for a in AXES},
            "seeds_within_bounds": sum(r["within_bounds"] for r in rows), "seeds": len(rows)}


def pooled(paths: list[str], reports: list[dict], command: str) -> dict:
    """The whole pooled report."""
    pairings, effort = collect(paths, reports)
    out = {"benchmark": "pool_peers", "command": command, "inputs": paths, "pairings": {},
           "bounds": {"rate_over_oracle": GOAL_RATE, "saturation": GOAL_SATURATION},
           "control_effort": {lib: {"per_seed": [rows[s] for s in sorted(rows)],
                                    "across_seeds": effort_across_seeds(list(rows.values()))}
                              for lib, rows in effort.items()}}
    for lib, pool in pairings.items():
        rows = [pool["rows"][s] for s in sorted(pool["rows"])]
        out["pairings"][lib] = {
            "pairing": f"{lib} / sbx", "fields": pool["fields"], "sbx": reports[0]["hyperparameters"]["sbx"],
            "sources": pool["sources"],
            "seeds": [r["seed"] for r in rows], "per_seed": rows, "across_seeds": across_seeds(rows)}
    return files.finite_json(out)


def _g(x) -> str:
    return "n/a" if x is None else f"{x:.3g}"


def _p(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def markdown(report: dict) -> str:
    """The pooled report as Markdown."""
    lines = reports.header("Peer benchmark pooled over seeds", report["command"], prov=report.get(reports.KEY))
    lines += reports.paragraph(
        "Per seed: the median over the seed's test scenarios of the per-rollout MSE ratio of the final policies "
        "(below 1: auvjax tracks better; a scenario that diverged under either is left out). Across seeds: the count "
        "above / below 1, the exact two-sided sign test, the geometric mean with its 95% interval (Student t on the "
        "logs), the median and the range.")
    for block in report["pairings"].values():
        clip = block["sbx"].get("grad_clip_global_norm")
        lines += [f"## {block['pairing']}", ""]
        lines += reports.paragraph(
            f"sbx's global-norm clip: {clip if clip is not None else 'none (stock Adam)'}"
            + (f"; auvjax-set's fields: {json.dumps(block['fields'])}" if block["fields"] else "")
            + f"; {len(block['seeds'])} seeds from " + ", ".join(f"`{s}`" for s in block["sources"]))
        lines += reports.table(
            ["seed", "scenarios kept (left out)", "ratio x", "y", "psi", "steady ratio x", "y", "psi"],
            ([r["seed"], f"{r['n']} ({r['excluded']})", *(_g(r[m][a]) for m in METRICS for a in AXES)]
             for r in block["per_seed"]))
        stats = [(m, a, block["across_seeds"][m][a]) for m in METRICS for a in AXES]
        lines += [""] + reports.table(
            ["metric", "axis", "seeds above 1 / below", "sign test p", "geometric mean [95%]", "median", "range"],
            ([m, a, f"{s['above_1']} / {s['below_1']}", _p(s["sign_test_p"]),
              f"{_g(s['geometric_mean'])} [{_g(s['ci95'][0])}, {_g(s['ci95'][1])}]", _g(s["median"]),
              f"{_g(s['min'])}-{_g(s['max'])}"] for m, a, s in stats)) + [""]
    b = report["bounds"]
    lines += ["## Control effort of the final policies", ""]
    lines += reports.paragraph(
        "Per library over its seeds (test scenarios): LRL's control rate over the oracle's and the compensator's "
        "saturation fraction, median and largest per axis x / y / psi; within bounds: the seeds at most "
        f"{b['rate_over_oracle']:g}x the oracle's rate and {b['saturation']:g} saturation on every axis.")

    def cell(s, name, k):
        return " / ".join(_g(s[name][a][k]) for a in AXES)

    lines += reports.table(
        ["library", "seeds", "rate / oracle, median", "largest", "saturation, median", "largest", "within bounds"],
        ([lib, s["seeds"], cell(s, "rate_over_oracle", "median"), cell(s, "rate_over_oracle", "max"),
          cell(s, "saturation", "median"), cell(s, "saturation", "max"),
          f"{s['seeds_within_bounds']} of {s['seeds']}"]
         for lib, s in ((lib, block["across_seeds"]) for lib, block in report["control_effort"].items())))
    return reports.document(lines)


def parse(argv) -> argparse.Namespace:
    """Command-line options (bad input: one line naming the flag, exit 2)."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("reports", nargs="+", metavar="REPORT", help="JSON reports of experiments/bench_peers.py")
    p.add_argument("--out", required=True, help="output path without suffix: writes OUT.json and OUT.md")
    return p.parse_args(argv)


def main(argv=None) -> int:
    """Read the reports, pool them per pairing over seeds, and write the JSON and the .md."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse(argv)
    json_path, md_path = output_paths(args.out, PROG)
    if len(set(args.reports)) != len(args.reports):
        cli.fail(PROG, "argument REPORT: a report is given twice")
    report = pooled(args.reports, [read_report(p) for p in args.reports],
                    shlex.join(["python", "experiments/pool_peers.py", *argv]))
    with cli.writing(PROG, "--out", json_path):
        reports.write(json_path, report, markdown)
    for block in report["pairings"].values():
        s = block["across_seeds"]["ratio"]
        print(f"{block['pairing']} over {len(block['seeds'])} seeds: " + "  ".join(
            f"{a} {s[a]['above_1']}/{s[a]['seeds']} above 1, geometric mean {_g(s[a]['geometric_mean'])} "
            f"[{_g(s[a]['ci95'][0])}, {_g(s[a]['ci95'][1])}], p {_p(s[a]['sign_test_p'])}" for a in AXES))
    print(f"wrote {json_path} and {md_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
