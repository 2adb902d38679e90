"""The path suite: L against LRL of trained compensators on paths seen in training and held out from it.

    python experiments/path_suite.py --run DIR [--run DIR ...] [--seed S] [--stream test|validation]
                                     [--eval-rollouts N] [--out experiments/results] [--name path_suite] [--tiny]
                                     [--compile-cache DIR|off]

Every `--run` (a folder `python -m auvjax.train` wrote) is evaluated, not retrained, on every path of SUITE: the
paper's circle, paths drawn from the training families and ranges of the `paths` preset, the same families outside
those ranges (radius, speed), and three families no preset trains on (an outward spiral, a lawnmower survey with 180
degree turns, a smooth random path). Each path is `--eval-rollouts` scenarios of the stream `--stream` of seed
`--seed` (the same for every run and path: the plant, disturbance and path draws pair up across runs), under the
first run's model error and disturbance; L and each LRL see the same scenarios and are compared paired
(`auvjax.evaluation.comparison`: a scenario that diverged under L or LRL is left out for both). A path is `seen` by
a run when its family is one the run trained on and its size and speed lie inside the run's training ranges (for a
run trained on one fixed path: that same path).

Beside L and each LRL, every path runs the classical designs an engineer would use on every path, on the same
scenarios: `dob` (the disturbance observer law at --dob BANDWIDTH,GAIN: k1 = kv = GAIN) and, where the first run's
thrusters lag, `dob+lead` (the same with the lead inversion of the lag at its time constant); each path's entry
gives their medians, outcomes, control rates and the paired median MSE ratio LRL / design per run (a run trained on
DOB has L = dob, so its LRL / dob is the residual's ratio to its base).

The first run is the headline: its results are `paths` in `<name>.json` and the goal of issue 13 is checked on it
(paired median MSE reduction >= 80% in x and y on every path, no more heading losses or divergences than L on any
path, and on the paper's circle a paired median LRL MSE ratio within 2x of every later run trained on that circle
alone). `<name>.md` tabulates every run. --out is checked writable before any work; bad input is one line and exit 2.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402

from common import check_report_args, command_line, pct  # noqa: E402

from auvjax import cli, files, report  # noqa: E402
from auvjax.checkpoint import load_policy, load_run  # noqa: E402
from auvjax.config import config_to_dict  # noqa: E402
from auvjax.evaluation import comparison, eval_sim, learned_rollout  # noqa: E402
from auvjax.metrics import AXES  # noqa: E402
from auvjax.outcomes import OUTCOMES  # noqa: E402
from auvjax.references import ReferenceConfig, candidates, drawn  # noqa: E402
from auvjax.rollout import make_rollout  # noqa: E402
from auvjax.stats import paired, summarize  # noqa: E402
from auvjax.streams import stream_key  # noqa: E402

PROG = "python experiments/path_suite.py"
# name -> (ReferenceConfig fields, what it is). The drawn paths take ReferenceConfig's default ranges (those the
# `paths` preset trains on) unless they name their own.
SUITE = {
    "circle": ({"reference": "circle"}, "the paper's circle: R 20 m, omega 0.1 rad/s, psi_d = 0.1 t (sideways)"),
    "sideways-circle": ({"reference": "circle", "random_path": True}, "psi_d = omega t circles, drawn"),
    "tangent-circle": ({"reference": "tangent-circle", "random_path": True}, "tangent-heading circles, drawn"),
    "lemniscate": ({"reference": "lemniscate", "random_path": True}, "Gerono lemniscates, drawn"),
    "line": ({"reference": "line", "random_path": True}, "straight lines at any course, drawn"),
    "zigzag": ({"reference": "zigzag", "random_path": True}, "zig-zag legs at 15-40 degrees with turns, drawn"),
    "wide-fast-circle": ({"reference": "tangent-circle", "random_path": True, "size_range": (40.0, 60.0),
                          "speed_range": (2.2, 2.6)}, "tangent-heading circles larger and faster than trained"),
    "fast-line": ({"reference": "line", "random_path": True, "speed_range": (2.2, 2.8)},
                  "straight lines faster than trained"),
    "spiral": ({"reference": "spiral", "random_path": True, "size_range": (5.0, 10.0), "speed_range": (0.5, 1.0)},
               "outward spirals from a start radius below the trained sizes (held-out family)"),
    "lawnmower": ({"reference": "lawnmower", "random_path": True, "size_range": (15.0, 30.0),
                   "speed_range": (0.5, 1.5)}, "survey legs of 30-60 m joined by 180 degree turns (held-out family)"),
    "wander": ({"reference": "wander", "random_path": True, "size_range": (15.0, 30.0), "speed_range": (0.5, 1.5)},
               "a smooth random path: random sinusoids across a course (held-out family)"),
}
TINY_SUITE = ("circle", "zigzag", "lawnmower")
GOAL = {"reduction_median": 0.8, "circle_ratio": 2.0}  # the thresholds (x and y), not tuned


def parse(argv) -> argparse.Namespace:
    """Command-line options; a run folder without a checkpoint is one line and exit 2."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--run", action="append", required=True, metavar="DIR",
                   help="trained run folder (repeat for several; the first is the headline)")
    p.add_argument("--seed", type=cli.bounded(int, 0, 2**31 - 1), default=None,
                   help="seed of the evaluation stream [the first run's seed]")
    p.add_argument("--stream", choices=("validation", "test"), default="test",
                   help="key stream of the scenarios: validation while developing, test to report [test]")
    p.add_argument("--eval-rollouts", type=cli.bounded(int, 1, 1 << 20), default=None,
                   help="scenarios per path (1 to 1048576) [256; --tiny: 4]")
    p.add_argument("--out", default="experiments/results",
                   help="output folder, checked writable before any work [experiments/results]")
    p.add_argument("--name", default="path_suite", help="file name of the report, without .md/.json [path_suite]")
    p.add_argument("--dob", default="10,4", metavar="BANDWIDTH,GAIN",
                   help="the classical rows' observer bandwidth [rad/s] and k1 = kv [1/s] (baselines.py's choice on "
                   "validation in the paper scenario) [10,4]")
    p.add_argument("--tiny", action="store_true", help=f"smoke-test size: paths {', '.join(TINY_SUITE)}, 4 "
                   "scenarios, 2 s")
    cli.add_compile_cache_flag(p)
    args = p.parse_args(argv)
    args.eval_rollouts = args.eval_rollouts or (4 if args.tiny else 256)
    check_report_args(p, args.run, args.name)
    try:
        bandwidth, gain = (float(v) for v in args.dob.split(","))
    except ValueError:
        bandwidth = gain = -1.0
    if not (0 < bandwidth <= 1e3 and 0 < gain <= 1e3):
        p.error(f"argument --dob: expected BANDWIDTH,GAIN, two numbers in (0, 1000], got {args.dob!r}")
    args.dob = (bandwidth, gain)
    return args


def classical_sims(sim, dob: tuple) -> dict:
    """The classical designs' simulations: dob, and dob+lead where the thrusters lag."""
    bandwidth, gain = dob
    ctl = sim.controller.replace(controller="dob", dob_bandwidth=(bandwidth,) * 3, k1=(gain,) * 3, kv=(gain,) * 3,
                                 actuator="none")
    out = {"dob": sim.replace(controller=ctl, comp_lowpass=0.0)}
    if sim.plant.thrust_lag > 0:
        lag = sim.plant.thrust_lag
        out["dob+lead"] = out["dob"].replace(controller=ctl.replace(actuator="lead", lag_hat=(lag,) * 3))
    return out


def classical_entry(designs: dict, learned) -> dict:
    """Each design's medians, outcomes, control rate, and the paired median MSE ratio LRL / design."""
    out = {}
    for name, run in designs.items():
        pair = paired({name: run, "LRL": learned}, base=name)
        s = pair["summaries"][name]
        out[name] = {"mse_median": summarize(*run)["mse_median"], "outcomes": summarize(*run)["outcomes"],
                     "control_rate": s["control_rate"], "n": pair["n"],
                     "lrl_ratio": pair["vs_base"]["LRL"]["ratio"]["median"]}
    return out


def _ranges(ref: ReferenceConfig) -> dict:
    """The (low, high) size and speed a path config may take (a fixed path: its own, the speed radius x omega on the
    families that turn at omega, the line speed on the others)."""
    if ref.random_path:
        return {"size": ref.size_range, "speed": ref.speed_range}
    turning = ref.reference in ("circle", "tangent-circle", "lemniscate", "lawnmower", "spiral")
    speed = ref.radius * ref.omega if turning else ref.line_speed
    return {"size": (ref.radius, ref.radius), "speed": (speed, speed)}


def seen(path: ReferenceConfig, trained: ReferenceConfig) -> bool:
    """Whether a run trained on `trained` saw this path: its family among the trained ones and its size and speed in
    the trained ranges (a run trained on one fixed path saw only that path)."""
    if path.reference not in candidates(trained):
        return False
    if not drawn(trained):
        return path == trained
    have, want = _ranges(path), _ranges(trained)
    return all(want[k][0] <= have[k][0] and have[k][1] <= want[k][1] for k in have)


def _cached(sim, key, n, cache: dict):
    """The law of `sim` alone on its scenarios of `key`, once per simulation (the compensator's low-pass, which it
    never touches, aside)."""
    tag = json.dumps(config_to_dict(sim.replace(comp_lowpass=0.0)), sort_keys=True)
    if tag not in cache:
        cache[tag] = jax.device_get(make_rollout(sim, n)(key)[:2])
    return cache[tag]


def _runs_of(policy, sim, key, n, cache: dict):
    """(L run, LRL run) on `sim`'s scenarios of `key`."""
    env, td3 = policy.config.env, policy.config.td3
    return _cached(sim, key, n, cache), jax.device_get(learned_rollout(env, td3, sim, n, policy.actor_params)(key)[:2])


def _path_result(cmp: dict, ref: ReferenceConfig, trained: ReferenceConfig, what: str) -> dict:
    """One path's entry: seen, paired reductions, outcome counts, medians and whether it meets the goal."""
    pair = cmp["paired"]
    out = {"seen": seen(ref, trained), "what": what, "reference": config_to_dict(ref),
           "paired": {"n": pair["n"], "excluded": pair["excluded"], "reduction_median": pair["reduction_median"],
                      "ratio": pair["ratio"], "reduction_of_means": pair["reduction_of_means"],
                      "steady": {"reduction_median": pair["steady"]["reduction_median"]}},
           "outcomes": {c: cmp[c]["outcomes"] for c in ("L", "LRL")},
           "mse_median": {c: cmp[c]["mse_median"] for c in ("L", "LRL")},
           "control_rate": {c: cmp[c]["control_rate"] for c in ("L", "LRL")}}
    red = pair["reduction_median"]
    out["meets"] = {"reduction": pair["n"] > 0 and all(red[a] is not None and red[a] >= GOAL["reduction_median"]
                                                        for a in ("x", "y")),
                    "outcomes": all(cmp["LRL"]["outcomes"][k] <= cmp["L"]["outcomes"][k]
                                    for k in ("heading_lost", "diverged"))}
    return out


def circle_only(policies: list) -> list[int]:
    """Indices of the runs after the first trained on the paper's circle alone (the fixed default reference)."""
    return [i for i, (_, pol) in enumerate(policies) if i and pol.config.env.sim.reference == ReferenceConfig()]


def goal(paths: dict, circle_ratios: list[dict]) -> dict:
    """The issue's goal on the headline run: every path meets both conditions, and on the circle its paired median
    MSE ratio to every circle-only run is within 2x (None: no circle-only run given)."""
    failing = [name for name, r in paths.items() if not (r["meets"]["reduction"] and r["meets"]["outcomes"])]
    circle_ok = None if not circle_ratios else all(c["median"][a] is not None and c["median"][a] <= GOAL["circle_ratio"]
                                                   for c in circle_ratios for a in ("x", "y"))
    return {"thresholds": GOAL, "paths_failing": failing, "circle_within_2x": circle_ok,
            "holds": not failing and circle_ok is not False}


def _counts(c: dict) -> str:
    return " / ".join(str(c[k]) for k in OUTCOMES)


def table(paths: dict) -> list[str]:
    """Markdown rows of one run's suite results."""
    def ratios(block) -> str:
        return " / ".join("n/a" if block[a] is None else f"{block[a]:.3g}" for a in AXES)

    def row(name, r):
        red, med, rate = r["paired"]["reduction_median"], r["mse_median"], r["control_rate"]
        mse = lambda c: " / ".join("n/a" if med[c][a] is None else f"{med[c][a]:.3g}" for a in ("x", "y"))
        rate_ratio = {a: rate["LRL"][a] / rate["L"][a] if rate["L"][a] else None for a in AXES}
        vs = "; ".join(f"{d}: {ratios(c['lrl_ratio'])}" for d, c in r.get("classical", {}).items())
        return [name, "yes" if r["seen"] else "no", r["paired"]["n"], " / ".join(pct(red[a]) for a in AXES),
                _counts(r["outcomes"]["L"]), _counts(r["outcomes"]["LRL"]), mse("L"), mse("LRL"),
                ratios(rate_ratio), "yes" if r["meets"]["reduction"] and r["meets"]["outcomes"] else "**no**",
                vs or "-"]

    return report.table(["path", "seen", "n paired", "paired median reduction x / y / psi", "L tracked / lost / div.",
                         "LRL tracked / lost / div.", "median MSE L x / y", "median MSE LRL x / y",
                         "control rate LRL / L x / y / psi", "meets goal",
                         "paired median ratio LRL / classical x / y / psi"],
                        (row(name, r) for name, r in paths.items()))


def markdown(res: dict) -> str:
    """The report."""
    g = res["goal"]
    lines = report.header(
        "Path suite: L against LRL on seen and held-out paths", res["command"],
        f"Scenarios: `{res['key']}`, {res['eval_rollouts']} per path, the same for every run and path; horizon "
        f"{res['horizon_s']:g} s; model error and disturbance of the first run; wall time {res['wall_s']:.0f} s.",
        prov=res.get(report.KEY))
    lines += ["Paired (`auvjax.evaluation.comparison`): a scenario that diverged under L or LRL is left out for both "
             "(`n paired`); the reduction is 1 - the median of the per-rollout MSE ratios LRL / L. Outcomes count all "
             "scenarios: tracked / heading_lost / diverged. `seen`: the path's family and its size and speed ranges "
             "were in the run's training.", "", "## Paths", ""]
    lines += [f"- `{name}`: {what}; {json.dumps(SUITE[name][0])}" for name, what in
              ((n, SUITE[n][1]) for n in res["paths"])]
    for run in res["runs"]:
        lines += ["", f"## `{run['run']}` (observation `{run['observation']}`, trained on `{run['trained_on']}`)", ""]
        lines += table(run["paths"])
    lines += ["", "## Goal (headline run: the first)", "",
              f"Paired median reduction >= {100 * GOAL['reduction_median']:.0f}% in x and y on every path and no more "
              f"heading losses or divergences than L: "
              + ("met on every path." if not g["paths_failing"] else "**not met** on " + ", ".join(g["paths_failing"])
                 + ".")]
    for cr in res["circle_vs_circle_only"]:
        lines.append(f"On the paper's circle, LRL of the headline run against LRL of `{cr['against']}` (paired over "
                     f"{cr['n']} scenarios, per-rollout MSE ratio): median x {cr['median']['x']:.3g}, y "
                     f"{cr['median']['y']:.3g}, psi {cr['median']['psi']:.3g}; that run's own paired median reduction "
                     f"against L there: x {pct(cr['own_reduction']['x'])}, y {pct(cr['own_reduction']['y'])}.")
    if g["circle_within_2x"] is not None:
        lines.append(f"Within {GOAL['circle_ratio']:g}x of every circle-only run in x and y: "
                     f"{'yes' if g['circle_within_2x'] else '**no**'}.")
    lines += ["", f"**Goal {'holds' if g['holds'] else 'does not hold'}.**"]
    return report.document(lines)


def main(argv=None) -> int:
    """Evaluate every run on the suite, write <name>.md/.json, print the tables."""
    args = parse(sys.argv[1:] if argv is None else argv)
    t_all = time.perf_counter()
    cli.use_compile_cache(args.compile_cache, PROG)
    out = cli.output_dir(PROG, "--out", args.out)
    try:
        policies = [(run, load_policy(run)) for run in args.run]
    except files.FileFormatError as err:
        cli.fail(PROG, f"argument --run: {err}")
    seed = args.seed
    if seed is None:
        try:
            seed = load_run(Path(args.run[0]))["seed"]
        except files.FileFormatError as err:
            cli.fail(PROG, f"argument --run: {args.run[0]} has no run.json with its seed ({err}); pass --seed")
    key = stream_key(seed, args.stream)
    head = policies[0][1].config
    horizon = 2.0 if args.tiny else head.eval_horizon
    base_sim = eval_sim(head.env, horizon)
    if args.tiny:
        base_sim = base_sim.replace(steady_t0=0.5 * horizon)
    names = TINY_SUITE if args.tiny else tuple(SUITE)
    cache: dict = {}
    raw: dict = {}
    runs = []
    for run, pol in policies:
        trained = pol.config.env.sim.reference
        paths = {}
        for name in names:
            ref = ReferenceConfig().replace(**SUITE[name][0])
            sim = base_sim.replace(reference=ref, comp_lowpass=pol.config.env.sim.comp_lowpass)
            base, learned = _runs_of(pol, sim, key, args.eval_rollouts, cache)
            raw[(run, name)] = learned
            paths[name] = _path_result(comparison(base, learned), ref, trained, SUITE[name][1])
            designs = {d: _cached(dsim, key, args.eval_rollouts, cache) for d, dsim in
                       classical_sims(sim, args.dob).items()}
            paths[name]["classical"] = classical_entry(designs, learned)
            print(f"{run} / {name}: reduction x {pct(paths[name]['paired']['reduction_median']['x'])} "
                  f"y {pct(paths[name]['paired']['reduction_median']['y'])}", file=sys.stderr, flush=True)
        runs.append({"run": run, "observation": pol.config.env.observation,
                     "trained_on": trained.families if trained.reference == "mix" else trained.reference
                     + (" (drawn)" if trained.random_path else " (fixed)"),
                     "training_reference": config_to_dict(trained), "paths": paths})
    circle_ratios = []
    for ci in circle_only(policies) if "circle" in names else ():
        pair = paired({"circle-only": raw[(policies[ci][0], "circle")], "head": raw[(policies[0][0], "circle")]},
                      base="circle-only")
        circle_ratios.append({"against": policies[ci][0], "n": pair["n"], **pair["vs_base"]["head"]["ratio"],
                              "own_reduction": runs[ci]["paths"]["circle"]["paired"]["reduction_median"]})
    res = {"command": command_line(), "seed": seed, "stream": args.stream,
           "key": f"stream_key({seed}, '{args.stream}')", "eval_rollouts": args.eval_rollouts, "horizon_s": horizon,
           "run": policies[0][0], "paths": runs[0]["paths"], "runs": runs, "circle_vs_circle_only": circle_ratios,
           "goal": goal(runs[0]["paths"], circle_ratios), "wall_s": time.perf_counter() - t_all}
    with cli.writing(PROG, "--out", out):
        report.write(out / f"{args.name}.json", res, markdown, compact=True)
    for run in runs:
        print(f"{run['run']} (trained on {run['trained_on']})")
        print("\n".join(table(run["paths"])))
    print(f"goal {'holds' if res['goal']['holds'] else 'does not hold'}; wall time {res['wall_s']:.0f} s; wrote "
          f"{out}/{args.name}.md and .json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
