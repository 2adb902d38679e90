"""Final quality at equal control effort: auvjax's front against sbx's, tracking error against control rate.

    .venv-peers/bin/python experiments/peer_front.py [--seeds 1000,...,1008] [--sbx-rate-weights 0.1,1]
                                                     [--episodes N] [--test-rollouts N] [--reuse DIR|off]
                                                     [--out experiments/results/peer_front]

Both libraries train on the `paper` preset (bench_peers' setup: its environment, budget and hyperparameter
mapping), every point on the same seeds. auvjax's points are settings along its smoothing knobs (AUVJAX_SETTINGS:
the preset's default, CAPS 10x stronger, CAPS off, a slower actor, and sbx's knob, the reward's action-rate
penalty at 0.1, with CAPS and without), each trained as one `python -m auvjax.sweep`
program over the seeds; sbx's are its default and the same environment with the action-rate penalty in the reward
(`rate_weight`, the one smoothing knob any library can use) at `--sbx-rate-weights`, each seed in one of the worker
processes of `bench_peers --many` (experiments/peers/many.py). With `--reuse DIR` (default runs/bench_peers_many,
what `bench_peers --many` saves) the two default points load the actors that run trained on these seeds instead
of training them again (only at the preset's budget).

Every final policy runs on its seed's test stream beside L and the oracle (bench_peers' `Evaluator`). Per point and
axis: the paired median MSE of LRL per seed (over the scenarios neither L nor LRL diverged on), pooled by seed as
`pool_peers.py` pools: the median over seeds and the geometric mean with its exact Student-t 95% interval; and
LRL's control rate over the oracle's, the median over seeds. The goal (GOAL): for every sbx point an auvjax point
with no more control rate over the oracle's on every axis (medians over seeds) and no higher MSE in x and y within
the pooled interval: the per-seed median of the per-rollout MSE ratio auvjax / sbx (paired on the same test
scenarios, `bench_peers.pair_libraries`) has a geometric mean whose 95% interval reaches down to 1 or below. The
issue asks for at least MIN_SEEDS seeds; a run on fewer is marked `partial` and claims no goal. Writes OUT.json,
OUT.md and OUT.png (both fronts, per axis).
"""
from __future__ import annotations

import argparse
import shlex
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_peers as bp  # noqa: E402
import numpy as np  # noqa: E402
from peers import many  # noqa: E402
from peers.report import rate_over_oracle  # noqa: E402

from auvjax import bench, cli, files  # noqa: E402
from auvjax import report as reports  # noqa: E402
from auvjax.metrics import AXES  # noqa: E402
from auvjax.stats import geometric_mean_ci  # noqa: E402

PROG = "python experiments/peer_front.py"
DEFAULT = "default"
AUVJAX_SETTINGS = {DEFAULT: {}, "caps 1.0": {"caps_temporal": 1.0, "caps_spatial": 1.0},
                   "caps off": {"caps_temporal": 0.0, "caps_spatial": 0.0}, "actor_lr 1e-4": {"actor_lr": 1e-4},
                   "rate_weight 0.1": {"rate_weight": 0.1},
                   "caps off, rate_weight 0.1": {"caps_temporal": 0.0, "caps_spatial": 0.0, "rate_weight": 0.1}}
SBX_RATE_WEIGHTS = (0.1, 1.0)  # besides the default (0): the smoothness study's middle and top rate weights
DEFAULT_SEEDS = tuple(many.many_seeds(9))  # trained by bench_peers --many 8,32 too (its N = 32 run: reused)
MIN_SEEDS = 9
DEFAULT_OUT = "experiments/results/peer_front"
GOAL = ("for every sbx point an auvjax point with no more control rate over the oracle's on every axis (medians over "
        "seeds) and no higher MSE in x and y within the pooled interval (the 95% interval of the geometric mean over "
        "seeds of the per-seed median per-rollout MSE ratio auvjax / sbx reaches 1 or below)")


# --- the points -------------------------------------------------------------------------------------------------

def sbx_setting(weight: float) -> str:
    """The name of sbx's point at the action-rate weight `weight` (0: the default)."""
    return DEFAULT if weight == 0 else f"rate_weight {weight:g}"


def point_summary(setting: str, rows: list[dict]) -> dict:
    """One point of a front from its per-seed rows (`mse` and `rate_over_oracle` per axis): the median over seeds,
    the geometric mean with its 95% interval, and the median rate over the oracle's."""
    out = {"setting": setting, "seeds": [r["seed"] for r in rows], "mse_median": {}, "mse_geometric_mean": {},
           "mse_ci95": {}, "control_rate_over_oracle": {}, "per_seed": rows}
    for a in AXES:
        mse = [r["mse"][a] for r in rows if r["mse"][a] is not None]
        rate = [r["rate_over_oracle"][a] for r in rows if r["rate_over_oracle"][a] is not None]
        gm, lo, hi = geometric_mean_ci(mse)
        out["mse_median"][a] = float(np.median(mse)) if mse else None
        out["mse_geometric_mean"][a], out["mse_ci95"][a] = gm, [lo, hi]
        out["control_rate_over_oracle"][a] = float(np.median(rate)) if rate else None
    return out


def no_more_rate(a: dict, s: dict) -> bool:
    """Whether auvjax point `a` asks for no more control rate over the oracle's than sbx point `s`, on every axis."""
    ra, rs = a["control_rate_over_oracle"], s["control_rate_over_oracle"]
    return all(ra[x] is not None and rs[x] is not None and ra[x] <= rs[x] for x in AXES)


def no_higher_mse(ratio: dict) -> bool:
    """Whether the pooled MSE ratio auvjax / sbx (per axis: geometric mean and ci95) allows 'no higher' in x and y."""
    return all(ratio[x]["ci95"][0] is not None and ratio[x]["ci95"][0] <= 1.0 for x in ("x", "y"))


def pooled_ratio(per_seed_ratios: list[dict]) -> dict:
    """Per axis the geometric mean over seeds of the per-seed median MSE ratios, with its 95% interval."""
    out = {}
    for a in AXES:
        gm, lo, hi = geometric_mean_ci([r[a] for r in per_seed_ratios if r[a] is not None])
        out[a] = {"geometric_mean": gm, "ci95": [lo, hi]}
    return out


def goal(auvjax: list[dict], sbx: list[dict], ratios: dict, seeds: int) -> dict:
    """GOAL checked: per sbx point the auvjax settings that match it; `met` (None when partial: fewer than
    MIN_SEEDS seeds). `ratios[(auvjax setting, sbx setting)]` is `pooled_ratio` of that pair."""
    rows = []
    for s in sbx:
        matched = [a["setting"] for a in auvjax
                   if no_more_rate(a, s) and no_higher_mse(ratios[a["setting"], s["setting"]])]
        rows.append({"sbx_setting": s["setting"], "matched_by": matched})
    met = all(r["matched_by"] for r in rows)
    return {"criterion": GOAL, "per_sbx_point": rows, "met": met if seeds >= MIN_SEEDS else None,
            "partial": seeds < MIN_SEEDS}


# --- training and evaluation --------------------------------------------------------------------------------------

def reused(folder: Path, lib: str, seeds: list[int], example) -> dict | None:
    """{seed: actor params} of `lib`'s default point from a bench_peers --many folder (None unless every seed is
    there, in one LIB-nN subfolder)."""
    from flax import serialization

    for sub in sorted(folder.glob(f"{lib}-n*")):
        if all((sub / f"{s}.msgpack").exists() for s in seeds):
            return {s: serialization.from_bytes(example, (sub / f"{s}.msgpack").read_bytes()) for s in seeds}
    return None


def train_point(lib: str, overrides: dict, seeds: list[int], episodes: int | None, example, reuse: Path | None):
    """(the actors {seed: params}, where they came from) of one point."""
    if not overrides and reuse is not None and episodes is None:
        params = reused(reuse, lib, seeds, example)
        if params is not None:
            return params, f"reused from {reuse}"
    with tempfile.TemporaryDirectory(prefix=f"front-{lib}-") as work:
        if lib == "auvjax":
            extra = [f"--grid={k}={v:g}" for k, v in overrides.items()]
            _, params, how = many.train_auvjax(seeds, Path(work), episodes, example, extra)
        else:
            _, params, how = many.train_sbx(seeds, Path(work), episodes, example, overrides.get("rate_weight", 0.0))
    return params, how["split"]


def evaluate_point(evaluator, lib: str, params: dict, bases: dict) -> tuple[list[dict], dict]:
    """Per seed: the paired median MSE of LRL and its rate over the oracle's on the test stream; and the test runs
    {seed: (per_rollout, diverged)} for pairing. `bases` keeps each seed's L and oracle runs across points."""
    rows, runs = [], {}
    for seed, run, result, c in many.test_comparisons(bp, evaluator, lib, params, bases):
        runs[seed] = run
        rows.append({"seed": seed, "mse": result["paired"]["LRL"]["mse_median"],
                     "rate_over_oracle": rate_over_oracle(c["control"]), "outcomes": c["outcomes"]})
    return rows, runs


# --- the report -----------------------------------------------------------------------------------------------

def _g(x) -> str:
    return "n/a" if x is None else f"{x:.3g}"


def markdown(report: dict) -> str:
    """The fronts as Markdown: one row per point, then the goal."""
    lines = reports.header("Final quality at equal control effort: auvjax's front against sbx's", report["command"],
                           prov=report.get(reports.KEY))
    lines += reports.paragraph(f"{len(report['seeds'])} seeds {report['seeds']}, {report['test_rollouts']} test "
                               "rollouts each; per point the paired median MSE of LRL per seed, pooled over seeds "
                               "(median, and geometric mean with its 95% interval), and LRL's control rate over the "
                               "oracle's (median over seeds).")
    cells = lambda p, k: " / ".join(_g(p[k][a]) for a in AXES)
    ci = lambda p: " / ".join(f"{_g(p['mse_geometric_mean'][a])} [{_g(p['mse_ci95'][a][0])}, "
                              f"{_g(p['mse_ci95'][a][1])}]" for a in AXES)
    lines += reports.table(("library", "setting", "trained", "median MSE x / y / psi", "geometric mean [95%]",
                            "rate / oracle x / y / psi"),
                           ((lib, p["setting"], p["trained"], cells(p, "mse_median"), ci(p),
                             cells(p, "control_rate_over_oracle")) for lib in bp.LIBRARIES for p in report[lib]))
    g = report["goal"]
    verdict = "not claimed (a partial run)" if g["partial"] else ("met" if g["met"] else "not met")
    lines += [""] + reports.paragraph(f"Goal: {g['criterion']}: {verdict}.", "; ".join(
        f"sbx {r['sbx_setting']}: " + (", ".join(r["matched_by"]) or "no auvjax point") for r in g["per_sbx_point"]))
    return reports.document(lines)


def plot(report: dict, path: Path) -> None:
    """Both fronts per axis: median MSE (geometric-mean interval as error bars) against rate over the oracle's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for ax, a in zip(axes, AXES):
        for lib, style in zip(bp.LIBRARIES, ("o-", "s--")):
            pts = sorted(report[lib], key=lambda p: p["control_rate_over_oracle"][a] or 0.0)
            x = [p["control_rate_over_oracle"][a] for p in pts]
            y = [p["mse_median"][a] for p in pts]
            err = np.array([[max(0.0, y_ - (p["mse_ci95"][a][0] or y_)), max(0.0, (p["mse_ci95"][a][1] or y_) - y_)]
                            for p, y_ in zip(pts, y)]).T
            ax.errorbar(x, y, yerr=err, fmt=style, label=lib, capsize=3)
            for p, x_, y_ in zip(pts, x, y):
                ax.annotate(p["setting"], (x_, y_), fontsize=7, textcoords="offset points", xytext=(4, 4))
        ax.set(xlabel="control rate / oracle's", ylabel=f"median MSE {a}", yscale="log", title=a)
        ax.legend()
    fig.tight_layout()
    with cli.writing(PROG, "--out", path):
        reports.write_figure(path, fig, dpi=90, colors=64)
    plt.close(fig)


# --- command line ----------------------------------------------------------------------------------------------

def _weights(text: str) -> list[float]:
    try:
        values = [float(p) for p in text.split(",")]
    except ValueError:
        values = []
    if not values or any(not 0 < v <= 100 for v in values) or len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(f"expected distinct comma-separated weights above 0 up to 100, got {text!r}")
    return values


def parse(argv) -> argparse.Namespace:
    """Command-line options (bad input: one line naming the flag, exit 2)."""
    _, n_test = bench.ttq_rollouts(argparse.Namespace(validation_rollouts=None, test_rollouts=None, quick=False))
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=bp._seeds, default=list(DEFAULT_SEEDS), metavar="S,S,...",
                   help=f"seeds of every point [default: {DEFAULT_SEEDS[0]}-{DEFAULT_SEEDS[-1]}]")
    p.add_argument("--sbx-rate-weights", type=_weights, default=list(SBX_RATE_WEIGHTS), metavar="W,...",
                   help=f"sbx's points besides its default: rate_weight values above 0 up to 100 [default: "
                        f"{','.join(f'{w:g}' for w in SBX_RATE_WEIGHTS)}]")
    p.add_argument("--episodes", type=cli.bounded(int, 1, 10**7), default=None,
                   help="training episodes (a smaller value for a smoke run) [default: the preset's]")
    p.add_argument("--test-rollouts", type=cli.bounded(int, 1, 1 << 20), default=n_test,
                   help=f"test scenarios per seed [default: {n_test}, as bench ttq]")
    p.add_argument("--reuse", default=str(many.ACTORS), metavar="DIR|off",
                   help=f"load the default points' actors from a bench_peers --many folder when it holds every seed "
                        f"(at the preset's budget only) [default: {many.ACTORS}]")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"output path without suffix [default: {DEFAULT_OUT}]")
    return p.parse_args(argv)


def main(argv=None) -> int:
    """Train every point of both fronts, evaluate on test, pool by seed, check the goal, write JSON, .md and .png."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse(argv)
    json_path, md_path = bp.output_paths(args.out, PROG)
    png_path = cli.output_file(PROG, "--out", json_path.with_suffix(".png"))
    bp.check_sbx(["sbx"])
    cfg = bp.bench_config(args.episodes)
    seeds, reuse = args.seeds, None if args.reuse == "off" else Path(args.reuse)
    evaluator = bp.Evaluator({lib: cfg for lib in bp.LIBRARIES}, bp.LIBRARIES, 1, args.test_rollouts)
    points = {"auvjax": list(AUVJAX_SETTINGS.items()),
              "sbx": [(sbx_setting(w), {"rate_weight": w} if w else {}) for w in [0.0, *args.sbx_rate_weights]]}
    report = {"benchmark": "peer_front", "command": shlex.join(["python", "experiments/peer_front.py", *argv]),
              "seeds": seeds, "test_rollouts": args.test_rollouts, "min_seeds": MIN_SEEDS,
              "budget_vector_steps": cfg.total_steps, "environment": bench.environment(bench.load_average())}
    runs: dict = {}
    bases: dict = {}  # each seed's L and oracle test runs, shared by every point
    for lib, settings in points.items():
        report[lib] = []
        for name, overrides in settings:
            params, trained = train_point(lib, overrides, seeds, args.episodes, bp.example_params(lib, cfg), reuse)
            rows, runs[lib, name] = evaluate_point(evaluator, lib, params, bases)
            report[lib].append({**point_summary(name, rows), "overrides": overrides, "trained": trained})
            p = report[lib][-1]
            print(f"{lib} {name} ({trained}): median MSE " + " / ".join(_g(p["mse_median"][a]) for a in AXES)
                  + ", rate / oracle " + " / ".join(_g(p["control_rate_over_oracle"][a]) for a in AXES), flush=True)
    ratios = {(a, s): pooled_ratio([bp.pair_libraries(runs["auvjax", a][k], runs["sbx", s][k])["ratio"]["median"]
                                    for k in seeds])
              for a, _ in points["auvjax"] for s, _ in points["sbx"]}
    report["goal"] = goal(report["auvjax"], report["sbx"], ratios, len(seeds))
    report["mse_ratio_auvjax_over_sbx"] = [{"auvjax": a, "sbx": s, **r} for (a, s), r in ratios.items()]
    with cli.writing(PROG, "--out", json_path):
        report = reports.write(json_path, files.finite_json(report), markdown, compact=True)
    plot(report, png_path)
    print(f"goal: {report['goal']['met']} (partial: {report['goal']['partial']}); wrote {json_path}, {md_path}, "
          f"{png_path}; {many.cpu()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
