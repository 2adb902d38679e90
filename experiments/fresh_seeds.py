"""Trained runs on seeds never used while developing: LRL against L, the strongest classical baseline and the oracle
on each run's test stream, paired, with issue 12's smoothing goal checked per run.

    python experiments/fresh_seeds.py --run DIR [--run DIR ...] [--out experiments/results/fresh_seeds]

Each DIR is a folder of `python -m auvjax.train --seed S --out DIR` (any flags). On the test stream of the run's seed
(its --eval-rollouts scenarios) the same scenarios are flown by L, the run's LRL, the disturbance-observer baseline
with the gains `experiments/baselines.py` chose on validation in the paper scenario (dob, bandwidth 10 rad/s,
k1 = kv = 4: its strongest classical baseline) and the oracle. Paired figures leave out every scenario any of the
four diverged on. Nothing here chooses: the runs are fixed before this reads their test streams.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402

from common import check_runs, command_line, pct  # noqa: E402
from smoothness import goal_check  # noqa: E402

from auvjax import checkpoint, cli, files, report  # noqa: E402
from auvjax.bench import environment  # noqa: E402
from auvjax.evaluation import eval_sim, learned_rollout, oracle_sim  # noqa: E402
from auvjax.metrics import AXES  # noqa: E402
from auvjax.rollout import make_rollout  # noqa: E402
from auvjax.stats import paired, summarize  # noqa: E402
from auvjax.streams import stream_key  # noqa: E402

PROG = "python experiments/fresh_seeds.py"
DOB = {"controller": "dob", "dob_bandwidth": (10.0, 10.0, 10.0), "k1": (4.0, 4.0, 4.0), "kv": (4.0, 4.0, 4.0)}
ROWS = ("L", "LRL", "dob", "oracle")


def flown(run: Path) -> tuple[int, dict]:
    """The run's seed and, per row, (per-rollout metrics, diverged) on the seed's test stream."""
    policy = checkpoint.load_policy(run)
    seed = checkpoint.load_run(run)["seed"]
    cfg, key = policy.config, stream_key(seed, "test")
    sim, n = eval_sim(cfg.env, cfg.eval_horizon), cfg.eval_rollouts
    sims = {"L": sim, "dob": sim.replace(controller=sim.controller.replace(**DOB)), "oracle": oracle_sim(sim)}
    runs = {name: make_rollout(s, n)(key)[:2] for name, s in sims.items()}
    runs["LRL"] = learned_rollout(cfg.env, cfg.td3, sim, n)(key, policy.actor_params)[:2]
    return seed, {name: jax.device_get(runs[name]) for name in ROWS}


def run_row(run: Path, seed: int, runs: dict) -> dict:
    """One run's paired table: per row its outcomes, median MSE, control rate and saturation over the kept scenarios,
    and its paired median reduction against L; LRL's goal standing (rates over the oracle's on the same scenarios)."""
    pair = paired(runs, base="L")
    rows = {}
    for name in ROWS:
        s, outcomes = pair["summaries"][name], summarize(*runs[name])["outcomes"]  # outcomes over all scenarios
        rows[name] = {"outcomes_all": outcomes, "mse_median": s["mse_median"], "control_rate": s["control_rate"],
                      "saturation_fraction": s["saturation_fraction"],
                      "reduction_median": None if name == "L" else pair["vs_base"][name]["reduction_median"]}
    lrl, oracle = rows["LRL"], rows["oracle"]
    lost = lrl["outcomes_all"]  # as the studies count it: heading lost or diverged
    goal = goal_check({a: lrl["control_rate"][a] / oracle["control_rate"][a] for a in AXES},
                      lrl["saturation_fraction"], {a: lrl["reduction_median"][a] for a in ("x", "y")},
                      float(lost["diverged"] + lost["heading_lost"]))
    return {"run": str(run), "seed": seed, "paired_n": pair["n"], "excluded": pair["excluded"], "rows": rows,
            "goal": goal}


def format_markdown(res: dict) -> str:
    """One table per run and the goal per run."""
    lines = report.header("Fresh seeds: LRL against L, the strongest classical baseline and the oracle, on test",
                          res["command"], prov=res.get(report.KEY))
    lines += report.paragraph(
        "Per run, the test stream of its seed; paired over the scenarios no row diverged on (`kept`); medians of the "
        "per-rollout MSE [m^2, m^2, rad^2], the control rate mean |dtau|/T [N/s, N/s, N m/s] and LRL's compensator "
        "saturation over the kept scenarios; `reduction` is 1 - the median per-rollout MSE ratio to L.")

    def row(name, r):
        red = "" if r["reduction_median"] is None else " / ".join(pct(r["reduction_median"][a]) for a in AXES)
        lost = r["outcomes_all"]
        return [name, f"{lost['heading_lost']} / {lost['diverged']}",
                " / ".join(f"{r['mse_median'][a]:.3g}" for a in AXES), red,
                " / ".join(f"{r['control_rate'][a]:.4g}" for a in AXES), f"{r['saturation_fraction']['y']:.3f}"]

    for r in res["runs"]:
        g = r["goal"]
        lines += [f"## `{r['run']}` (seed {r['seed']}; kept {r['paired_n']}, left out {r['excluded']})", ""]
        lines += report.table(["row", "heading lost / diverged (all scenarios)", "median MSE x / y / psi",
                               "reduction vs L x / y / psi", "control rate x / y / psi", "saturation y"],
                              (row(name, x) for name, x in r["rows"].items()))
        lines += [""] + report.paragraph(
            "Goal (LRL rate at most 2x the oracle's, saturation at most 0.05 on every axis, reduction at least 90% on "
            "x and y): rate / oracle " + " / ".join(f"{g['rate_over_oracle'][a]:.2f}" for a in AXES)
            + ", saturation " + " / ".join(f"{g['saturation_fraction'][a]:.3f}" for a in AXES)
            + f": **{'met' if g['feasible'] else 'not met'}**.")
    met = sum(r["goal"]["feasible"] for r in res["runs"])
    lines.append(f"Runs meeting the whole goal: {met} of {len(res['runs'])}.")
    return report.document(lines)


def parse(argv) -> argparse.Namespace:
    """Command-line options; a folder without a trained run is one line and exit 2."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--run", action="append", required=True, metavar="DIR",
                   help="a folder of python -m auvjax.train (repeatable)")
    p.add_argument("--out", default="experiments/results/fresh_seeds", metavar="STEM",
                   help="output stem: STEM.md and STEM.json [experiments/results/fresh_seeds]")
    cli.add_compile_cache_flag(p)
    args = p.parse_args(argv)
    check_runs(p, args.run)
    return args


def main(argv=None) -> int:
    """Evaluate every run on its test stream and write the tables."""
    args = parse(sys.argv[1:] if argv is None else argv)
    cli.use_compile_cache(args.compile_cache, PROG)
    path = cli.output_file(PROG, "--out", args.out + ".json")
    rows = []
    for run in map(Path, args.run):
        try:
            seed, runs = flown(run)
        except files.FileFormatError as err:
            cli.fail(PROG, f"argument --run: {err}")
        rows.append(run_row(run, seed, runs))
    res = {"command": command_line(), "environment": environment(), "stream": "test", "dob": DOB, "runs": rows}
    with cli.writing(PROG, "--out", path):
        report.write(path, res, format_markdown, compact=True)
    print(format_markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
