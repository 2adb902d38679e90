"""What a classical lag-aware law reaches inside the residual goal's rate bound: the lead inversion on DOB, chosen
among the cells whose control rate stays within 1.2x DOB's, against DOB, in the realistic scenario.

    python experiments/lead_bound.py [--seeds 962-964] [--rollouts 256] [--bandwidths dob|B,...]
                                     [--out experiments/results/lead_bound] [--tiny] [--compile-cache DIR|off]

1. DOB tuned as `residual.py` tunes it (`baselines.FAMILIES`' dob grid on the first seed's VALIDATION stream, the
   lowest `baselines.score`).
2. The lead inversion on that DOB (`--actuator lead`) over a grid of its gains k1 = kv, its rate filter and its
   model of the lag lag_hat (a lag_hat below the plant's 0.2 s inverts less of the lag, at a lower rate), on DOB's
   bandwidth or on each of `--bandwidths`, on the same VALIDATION stream, paired with DOB. Chosen: among the cells
   whose control rate is at most 1.2x DOB's on every axis and that lose no more rollouts than DOB, the lowest
   `baselines.score`; none if no cell is within.
3. DOB and the chosen lead cell on the TEST streams of every seed (the same scenarios for both), pooled: the paired
   median ratio of per-scenario MSE to DOB, the control rates, the outcomes.
Writes lead_bound.md and lead_bound.json into --out (checked writable before any work).
"""
from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from baselines import FAMILIES, GAINS, run_cells, score, tune_grid, uniform  # noqa: E402
from common import fmt, parse_seeds, pool, run_study  # noqa: E402
from residual import (LEAD_FILTERS, RATE_BOUND, classical_runs, design_sim, designs, scenario_config,  # noqa: E402
                      within_bounds)

from auvjax import cli, report, sharding  # noqa: E402
from auvjax.evaluation import eval_sim  # noqa: E402
from auvjax.metrics import AXES  # noqa: E402
from auvjax.stats import paired, summarize  # noqa: E402
from auvjax.streams import stream_key  # noqa: E402

PROG = "python experiments/lead_bound.py"
LAG_HATS = (0.05, 0.1, 0.2)  # the lead's model of the 0.2 s lag [s]: a quarter, half and all of it
FILTERS = LEAD_FILTERS + (0.5, 1.0)  # residual.py's rate filters and two heavier ones [s]


def parse(argv) -> argparse.Namespace:
    """Command-line options."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="962-964",
                   help="seeds: the first one's validation stream chooses, every one's test stream reports "
                        "[default: 962-964]")
    p.add_argument("--rollouts", type=cli.bounded(int, 2, 65536), default=256,
                   help="rollouts per stream and cell [default: 256]")
    p.add_argument("--bandwidths", default="dob", metavar="dob|B,...",
                   help="the lead grid's observer bandwidths: dob (the tuned DOB's) or a comma list in (0, 1000] "
                        "rad/s [default: dob]")
    p.add_argument("--tiny", action="store_true", help="the tiny preset's short horizon (for the tests)")
    p.add_argument("--out", default="experiments/results/lead_bound", help="output folder")
    cli.add_compile_cache_flag(p)
    args = p.parse_args(argv)
    args.seeds = parse_seeds(p, args.seeds)
    args.bandwidths = None if args.bandwidths == "dob" else parse_bandwidths(p, args.bandwidths)
    return args


def parse_bandwidths(p, text: str) -> tuple[float, ...]:
    """A comma list of distinct bandwidths in (0, 1000] rad/s, else a one-line error naming --bandwidths."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if not values or len(set(values)) < len(values) or not all(0 < v <= 1e3 for v in values):
        p.error(f"argument --bandwidths: expected dob or a comma list of distinct values in (0, 1000], got {text!r}")
    return values


def lead_cells(dob_cell: dict, bandwidths=None) -> list[dict]:
    """The lead grid on DOB's chosen bandwidth (or on each of `bandwidths`): gains x rate filters x lag models."""
    return [{"dob_bandwidth": b, "k1": k, "kv": k, "lead_filter": f, "lag_hat": h}
            for b, k, f, h in itertools.product(bandwidths or (dob_cell["dob_bandwidth"],), GAINS[:3], FILTERS,
                                                LAG_HATS)]


def choose_cell(screened: list[dict], base: dict) -> int | None:
    """The index of the lowest `baselines.score` among the cells (summaries) within `residual.within_bounds` of
    the base's summary, or None when none is."""
    ok = [i for i, s in enumerate(screened) if within_bounds({"row": s, "base": base})]
    return min(ok, key=lambda i: score(screened[i])) if ok else None


def study(args) -> dict:
    """Tune DOB, screen the lead grid on validation, report DOB and the chosen lead cell on test."""
    cfg = scenario_config("realistic", args.tiny)
    sim = eval_sim(cfg.env, cfg.eval_horizon)
    mesh = sharding.rollout_mesh(args.rollouts, 1)
    val = stream_key(args.seeds[0], "validation")
    dob_grid = FAMILIES["dob"][1]  # as residual.py's tune chooses DOB
    pick, tuned, _ = tune_grid(sim, "dob", dob_grid, val, args.rollouts, mesh)
    dob_cell, dob_val = dob_grid[pick], tuned[pick]
    dob = design_sim(sim, "dob", dob_cell)
    lead_sim = designs(sim)["dob+lead"][0]
    cells = lead_cells(dob_cell, args.bandwidths)
    screened = [summarize(*r) for r in run_cells(lead_sim, "dob", cells, [val] * len(cells), args.rollouts, mesh)]
    screen = [{"cell": c, "mse_median": s["mse_median"], "control_rate": s["control_rate"],
               "within": within_bounds({"row": s, "base": dob_val})} for c, s in zip(cells, screened)]
    dob_summary = {"mse_median": dob_val["mse_median"], "control_rate": dob_val["control_rate"]}
    out = {"dob_cell": dob_cell, "bandwidths": args.bandwidths, "validation": {"dob": dob_summary, "cells": screen},
           "chosen": None, "test": None}
    best = choose_cell(screened, dob_val)
    if best is None:
        return out
    out["chosen"] = cells[best]
    test = [stream_key(s, "test") for s in args.seeds]
    chosen_sim = lead_sim.replace(controller=lead_sim.controller.replace(**uniform(cells[best])))
    runs = {"dob": pool(classical_runs(dob, test, args.rollouts, mesh)),
            "dob+lead (rate-bounded)": pool(classical_runs(chosen_sim, test, args.rollouts, mesh))}
    pair = paired(runs, base="dob")
    out["test"] = {"n": pair["n"], "excluded": pair["excluded"],
                   "rows": {name: {"mse_median": s["mse_median"], "control_rate": s["control_rate"],
                                   "outcomes": s["outcomes"]} for name, s in pair["summaries"].items()},
                   "paired_ratio_to_dob": pair["vs_base"]["dob+lead (rate-bounded)"]["ratio"]["median"]}
    return out


def relative(cell: dict, dob: dict) -> tuple[dict, float]:
    """A screened cell's median MSE over DOB's per axis, and its control rate over DOB's on its highest axis."""
    return ({a: cell["mse_median"][a] / dob["mse_median"][a] for a in AXES},
            max(cell["control_rate"][a] / dob["control_rate"][a] for a in AXES))


def extremes(cells: list[dict], dob: dict) -> tuple:
    """(cell, relative MSE, relative rate) of the lowest larger-of-x-and-y MSE among the cells within the bound, of
    the same at any rate, and of the lowest rate among those at most 0.5x DOB's median in x and y (None where none)."""
    rows = [(c, *relative(c, dob)) for c in cells]
    worst_xy = lambda row: max(row[1]["x"], row[1]["y"])
    inside = [row for row in rows if row[0]["within"]]
    half = [row for row in rows if worst_xy(row) <= 0.5]
    return (min(inside, key=worst_xy) if inside else None, min(rows, key=worst_xy),
            min(half, key=lambda row: row[2]) if half else None)


def bandwidth_table(res: dict) -> list[str]:
    """Per bandwidth of the lead grid: the cells within the bound and `extremes`' three, on validation."""
    dob, cells = res["validation"]["dob"], res["validation"]["cells"]
    xy = lambda row: "none" if row is None else f"{max(row[1]['x'], row[1]['y']):.3g} ({row[2]:.2f}x rate)"
    rows = []
    for b in res["bandwidths"]:
        mine = [c for c in cells if c["cell"]["dob_bandwidth"] == b]
        inside, best, cheap = extremes(mine, dob)
        rows.append([f"{b:g}", sum(c["within"] for c in mine), xy(inside), xy(best),
                     "none" if cheap is None else f"{cheap[2]:.2f}x"])
    return ["Per bandwidth on validation (x / y: the larger of the two medians over DOB's; rate: on the highest axis "
            "over DOB's):", "", *report.table(["bandwidth [rad/s]", "cells within the bound", "best x / y within it",
                                                "best x / y at any rate", "least rate at 0.5x or less"], rows)]


def markdown(res: dict) -> str:
    """The report."""
    cells = res["validation"]["cells"]
    lines = [f"# The lead inversion inside the rate bound ({RATE_BOUND}x DOB's), realistic scenario", "",
             f"`{res['command']}`; seeds {res['seeds']}, {res['rollouts']} rollouts per stream; DOB's cell "
             f"{res['dob_cell']}" + ("." if res["bandwidths"] is None else
                                     f"; the lead grid on the bandwidths {list(res['bandwidths'])} rad/s."), "",
             f"Validation (seed {res['seeds'][0]}): {sum(c['within'] for c in cells)} of {len(cells)} lead cells "
             f"within the bound; chosen: {res['chosen']}.", ""]
    inside, _, half = extremes(cells, res["validation"]["dob"])
    if inside:
        g, m, r = inside
        lines.append(f"Inside the bound on validation the lowest x / y median MSE over DOB's is {m['x']:.3g} / "
                     f"{m['y']:.3g} ({g['cell']}, {r:.2f}x DOB's rate on its highest axis).")
    if half:
        g, m, r = half
        lines.append(f"The lowest rate among the cells at most 0.5x DOB's median in x and y on validation is "
                     f"{r:.2f}x DOB's on its highest axis ({g['cell']}: {m['x']:.3g} / {m['y']:.3g}).")
    if res["bandwidths"] is not None:
        lines += [""] + bandwidth_table(res)
    lines.append("")
    if res["test"] is not None:
        lines += ["| row | median MSE x / y / psi | control rate x / y / psi | outcomes |", "|---|---|---|---|"]
        for name, r in res["test"]["rows"].items():
            mse = " / ".join(fmt(r["mse_median"][a]) for a in AXES)
            rate = " / ".join(f"{r['control_rate'][a]:.0f}" for a in AXES)
            lines.append(f"| {name} | {mse} | {rate} | {r['outcomes']} |")
        ratio = res["test"]["paired_ratio_to_dob"]
        lines += ["", f"Paired median MSE ratio to DOB on test ({res['test']['n']} scenarios): "
                  + " / ".join(f"{ratio[a]:.3g}" for a in AXES) + " (x / y / psi)."]
    return report.document(lines)


def main(argv=None) -> int:
    """Run the screen; write lead_bound.md and .json."""
    args = parse(sys.argv[1:] if argv is None else argv)
    res, out = run_study(PROG, args, "lead_bound", lambda: {"rollouts": args.rollouts, **study(args)}, markdown)
    print(markdown(res), end="")
    print(f"wall time {res['wall_s']:.0f} s; wrote {out}/lead_bound.md, .json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
