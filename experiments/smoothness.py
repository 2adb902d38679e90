"""Smooth compensation: a sweep over smoothing method x weight, chosen on validation, reported on test.

    python experiments/smoothness.py [--seeds 200,201,202] [--devices 2] [--tiny] [--out experiments/results]

Every setting is one member config, the unsmoothed `paper-td3` preset plus one smoothing setting, of ONE vmapped,
sharded population (`auvjax.sweep.run_sweep`; every smoothing weight is a traced field): no smoothing; CAPS
(`caps_temporal` = `caps_spatial` = w); the action-rate penalty (`rate_weight` = w); the penalty on the rate of
the whole command, compensator and nominal law (`rate_weight` = `nominal_rate_weight` = w: the nominal law reacts to
the jitter a compensator causes, `control_rate_split.py`); the low-pass on the
compensator's output (`comp_lowpass` = tc). Each member is evaluated on its seed's VALIDATION stream (by the
sweep, L and LRL) beside the oracle there; the setting is chosen on those numbers alone, by the goal of the
issue: the LRL control rate at most GOAL_RATE x the oracle's on every axis, the compensator's saturation fraction
at most GOAL_SATURATION on every axis and the paired median MSE reduction against L at least GOAL_REDUCTION on x
and y, each the median over seeds (robust to one seed whose training fails; `criterion` in the JSON says how
misses rank). Every setting is then evaluated on
its seeds' TEST streams with L, the oracle and the nominal law with retuned gains (chosen on validation,
`paper_table1.retune`) beside it, for the report: `smoothness.md`/`.json`, `smoothness_pareto.png` (median MSE
against control rate per axis) and the forces of test rollout 0 without smoothing and with the chosen setting
(`smoothness_forces_before.png`, `smoothness_forces_after.png`).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

# Importing these starts no JAX backend, so main() can still split the host into devices first.
import jax  # noqa: E402
import numpy as np  # noqa: E402

from common import command_line, pool  # noqa: E402
from paper_table1 import experiment_config, retune  # noqa: E402

from auvjax import config, report, sharding, sweep  # noqa: E402
from auvjax.evaluation import eval_sim, learned_rollout, oracle_sim, traces  # noqa: E402
from auvjax.metrics import AXES  # noqa: E402
from auvjax.plots import plot_forces  # noqa: E402
from auvjax.rollout import make_rollout  # noqa: E402
from auvjax.stats import paired, summarize  # noqa: E402
from auvjax.streams import stream_key  # noqa: E402

GOAL_RATE, GOAL_SATURATION, GOAL_REDUCTION = 2.0, 0.05, 0.90
METHODS = {"none": (), "caps": ("caps_temporal", "caps_spatial"), "rate": ("rate_weight",),
           "nominal-rate": ("rate_weight", "nominal_rate_weight"), "lowpass": ("comp_lowpass",)}
WEIGHTS = {"caps": (0.1, 1.0, 10.0), "rate": (0.01, 0.1, 1.0), "nominal-rate": (0.01, 0.1, 1.0),
           "lowpass": (0.2, 0.5, 1.0)}


def goal_check(ratio: dict, sat: dict, red: dict, lost: float) -> dict:
    """One setting's standing against the goal from its validation figures (medians over seeds): `ratio` LRL's
    control rate over the oracle's and `sat` its saturation fraction per axis, `red` the paired median reduction on x
    and y, `lost` the rollouts lost or diverged."""
    bounds = all(ratio[a] <= GOAL_RATE and sat[a] <= GOAL_SATURATION for a in AXES)
    tracking = all(red[a] >= GOAL_REDUCTION for a in red)
    return {"rate_over_oracle": ratio, "saturation_fraction": sat, "reduction_median": red, "meets_bounds": bounds,
            "meets_reduction": tracking, "feasible": bounds and tracking, "lost": lost}


def goal_score(v: dict) -> tuple:
    """The choice's order on a `goal_check` (highest wins): meeting all of the goal, then the reduction; then the
    fewest lost rollouts; then the highest mean x, y reduction (feasible) or the lowest worst-axis rate ratio."""
    return (v["feasible"], v["meets_reduction"], -v["lost"],
            float(np.mean(list(v["reduction_median"].values()))) if v["feasible"]
            else -max(v["rate_over_oracle"].values()))


def parse(argv) -> argparse.Namespace:
    """Command-line options."""
    p = argparse.ArgumentParser(prog="python experiments/smoothness.py", description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default=None, help="training seeds, a comma list (fresh ones) [200,201,202; --tiny: "
                   "200]")
    p.add_argument("--devices", type=int, default=2, help="CPU devices to split the host into [2]")
    p.add_argument("--eval-rollouts", type=int, default=None, help="rollouts per stream and seed [256; --tiny: 4]")
    p.add_argument("--tiny", action="store_true", help="smoke-test size: the tiny preset, one weight per method")
    p.add_argument("--methods", default=None, help="the methods to study besides none, a comma list of "
                   f"{', '.join(m for m in METHODS if m != 'none')} [all]")
    p.add_argument("--out", default="experiments/results", help="output folder [experiments/results]")
    args = p.parse_args(argv)
    args.methods = [m for m in METHODS if m != "none"] if args.methods is None else args.methods.split(",")
    if not args.methods or any(m not in METHODS or m == "none" for m in args.methods) \
            or len(set(args.methods)) != len(args.methods):
        p.error(f"argument --methods: expected distinct names from {', '.join(m for m in METHODS if m != 'none')}, "
                f"got {','.join(args.methods)!r}")
    try:
        args.seeds = [int(s) for s in (args.seeds or ("200" if args.tiny else "200,201,202")).split(",")]
    except ValueError:
        p.error(f"argument --seeds: expected a comma list of integers, got {args.seeds!r}")
    if len(set(args.seeds)) != len(args.seeds) or min(args.seeds) < 0:
        p.error("argument --seeds: need distinct non-negative seeds")
    if args.devices < 1:
        p.error("argument --devices: must be >= 1")
    args.eval_rollouts = args.eval_rollouts or (4 if args.tiny else 256)
    if args.eval_rollouts < 1:
        p.error("argument --eval-rollouts: must be >= 1")
    return args


def settings(tiny: bool, methods=tuple(m for m in METHODS if m != "none")) -> list[tuple[str, float, dict]]:
    """(method, weight, config values) of every setting of `methods`; `none` first."""
    out = [("none", 0.0, {})]
    for method, fields in METHODS.items():
        if method in methods:
            for w in WEIGHTS[method][1:2] if tiny else WEIGHTS[method]:
                out.append((method, w, {f: w for f in fields}))
    return out


def main(argv=None) -> int:
    """Run the study and write its report."""
    args = parse(sys.argv[1:] if argv is None else argv)
    sharding.use_cpu_devices(args.devices)
    t_all = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = experiment_config(args.tiny).replace(eval_rollouts=args.eval_rollouts)
    fields = sweep.Fields(base)
    base = fields.apply(base, {f: 0.0 for fs in METHODS.values() for f in fs})  # unsmoothed, whatever the preset
    grid = settings(args.tiny, args.methods)
    members = []
    for i, (method, weight, values) in enumerate(grid):
        cfg = fields.apply(base, values)
        for seed in args.seeds:
            members.append(sweep.Member(len(members), i, 0, seed, {"method": method, "weight": weight}, cfg))
    spec = sweep.SweepSpec(preset="tiny" if args.tiny else "paper-td3", seeds=tuple(args.seeds))
    print(f"training {len(members)} members ({len(grid)} settings x {len(args.seeds)} seeds) on "
          f"{len(jax.devices())} device(s)", file=sys.stderr, flush=True)
    result = sweep.run_sweep(spec, members, progress=True, plot=False)
    train_s = result.seconds

    # the floor and the baselines per seed and stream (no compensator: the smoothing fields change nothing there)
    n, horizon = args.eval_rollouts, base.eval_horizon
    sim = eval_sim(base.env, horizon)
    gains = retune(base, 128 if not args.tiny else 4, args.seeds[0])["chosen"]
    tuned = sim.replace(controller=sim.controller.replace(k1=(gains["k1"],) * 3, kv=(gains["kv"],) * 3))
    fixed = {name: jax.jit(make_rollout(s, n)) for name, s in (("L", sim), ("oracle", oracle_sim(sim)),
                                                                ("retuned", tuned))}
    runs = {(name, seed, stream): jax.device_get(run(stream_key(seed, stream))[:2])
            for name, run in fixed.items() for seed in args.seeds for stream in ("validation", "test")}
    oracle_rate = {seed: summarize(*runs[("oracle", seed, "validation")])["control_rate"] for seed in args.seeds}

    def validation_row(i):
        """Median over seeds of the validation numbers of setting i (LRL from the sweep's own evaluation)."""
        evals = [(m, result.evals[m.index]) for m in members if m.setting == i]
        ratio = {a: float(np.median([e["LRL"]["control_rate"][a] / oracle_rate[m.seed][a] for m, e in evals]))
                 for a in AXES}
        sat = {a: float(np.median([e["LRL"]["saturation_fraction"][a] for _, e in evals])) for a in AXES}
        red = {a: float(np.median([e["paired"]["reduction_median"][a] for _, e in evals])) for a in ("x", "y")}
        lost = [e["LRL"]["outcomes"]["diverged"] + e["LRL"]["outcomes"]["heading_lost"] for _, e in evals]
        return goal_check(ratio, sat, red, float(np.median(lost)))

    validation = [validation_row(i) for i in range(len(grid))]
    chosen = max(range(len(grid)), key=lambda i: goal_score(validation[i]))

    # test: every setting, pooled over seeds, paired with L, the oracle and the retuned law on the same scenarios
    programs: dict = {}
    test_rows = []
    for i, (method, weight, _) in enumerate(grid):
        per_seed = []
        for m in (m for m in members if m.setting == i):
            key = (m.cfg.env.sim.comp_lowpass,)
            if key not in programs:
                programs[key] = jax.jit(learned_rollout(m.cfg.env, m.cfg.td3, eval_sim(m.cfg.env, horizon), n))
            lrl = jax.device_get(programs[key](stream_key(m.seed, "test"), result.actors[m.index])[:2])
            per_seed.append({"LRL": lrl, **{k: runs[(k, m.seed, "test")] for k in fixed}})
        pooled = {k: pool([r[k] for r in per_seed]) for k in per_seed[0]}
        pair = paired(pooled, base="L")
        test_rows.append({"method": method, "weight": weight, "n": pair["n"], "excluded": pair["excluded"],
                          "summaries": pair["summaries"], "vs_L": pair["vs_base"],
                          "reduction_median": pair["vs_base"]["LRL"]["reduction_median"],
                          "all": {k: summarize(*v) for k, v in pooled.items()}})
    figures = write_figures(out, grid, test_rows, chosen, members, result, base, horizon)
    res = {"command": command_line(), "preset": spec.preset, "seeds": args.seeds, "devices": len(jax.devices()),
           "select_stream": "validation", "report_stream": "test",
           "goal": {"rate_over_oracle_max": GOAL_RATE, "saturation_fraction_max": GOAL_SATURATION,
                    "reduction_median_min_xy": GOAL_REDUCTION},
           "criterion": f"on validation (median over seeds), the goal: LRL control rate <= {GOAL_RATE:g} x the "
                        f"oracle's and compensator saturation <= {GOAL_SATURATION:g} on every axis, paired median "
                        f"MSE reduction against L >= {GOAL_REDUCTION:.0%} on x and y; settings meeting all of it "
                        "first (then the highest mean x, y reduction), then those meeting the reduction, then the "
                        "rest; within the last two, fewest lost rollouts, then the lowest worst-axis rate ratio",
           "settings": [{"method": m, "weight": w, "values": v, "validation": validation[i], "test": test_rows[i]}
                        for i, (m, w, v) in enumerate(grid)],
           "chosen": {"method": grid[chosen][0], "weight": grid[chosen][1], "values": grid[chosen][2],
                      **{k: validation[chosen][k] for k in ("feasible", "meets_bounds", "meets_reduction")}},
           "members": result.rows, "retuned_gains": gains, "config": config.config_to_dict(base),
           "figures": figures,
           "wall_s": {"sweep": train_s, "total": time.perf_counter() - t_all}}
    report.write(out / "smoothness.json", res, markdown, compact=True)
    print("\n".join(table(res)))
    print(f"chosen on validation: {grid[chosen][0]} {grid[chosen][1]:g}; wall time {res['wall_s']['total']:.0f} s; "
          f"wrote {out}/smoothness.md, .json and {len(figures)} figures")
    return 0


def write_figures(out, grid, rows, chosen, members, result, base, horizon) -> list[str]:
    """The Pareto plot of median MSE against control rate per axis, and the forces before and after."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    markers = {"none": "o", "caps": "s", "rate": "^", "nominal-rate": "v", "lowpass": "D"}
    for j, (ax, a) in enumerate(zip(axes, AXES)):
        for name, style in (("L", "kx"), ("retuned", "g+"), ("oracle", "r*")):
            s = rows[0]["all"][name]
            ax.plot(s["control_rate"][a], s["mse_median"][a], style, ms=11, label=name)
        for i, r in enumerate(rows):
            s = r["all"]["LRL"]
            ax.plot(s["control_rate"][a], s["mse_median"][a], markers[r["method"]], color=f"C{i % 10}",
                    mec="k" if i == chosen else "none", ms=9 if i == chosen else 7,
                    label=f"LRL {r['method']} {r['weight']:g}" + (" (chosen)" if i == chosen else ""))
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(f"control rate {a} [{'N m' if a == 'psi' else 'N'}/s]")
        ax.set_ylabel(f"median MSE {a}")
        ax.grid(alpha=0.3, which="both")
    axes[-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.suptitle("test streams: median MSE against mean control rate (lower left is better)")
    fig.tight_layout()
    report.write_figure(out / "smoothness_pareto.png", fig, dpi=110)
    plt.close(fig)
    files = ["smoothness_pareto.png"]
    # the seed shown: the one whose unsmoothed compensator lost the fewest validation rollouts (a typical one)
    lost = lambda m: sum(result.evals[m.index]["LRL"]["outcomes"][o] for o in ("heading_lost", "diverged"))
    seed = min((m for m in members if m.setting == 0), key=lost).seed
    for name, i in (("before", 0), ("after", chosen)):
        m = next(m for m in members if m.setting == i and m.seed == seed)
        tr = traces(m.cfg.env, m.cfg.td3, result.actors[m.index], stream_key(seed, "test"), horizon)
        label = "no smoothing" if i == 0 else f"{grid[i][0]} {grid[i][1]:g}"
        plot_forces(tr["LRL"], out / f"smoothness_forces_{name}.png", base.env.sim.plant.tau_max,
                    f"LRL forces, {label} (seed {seed}, test rollout 0)")
        files.append(f"smoothness_forces_{name}.png")
    return files


def table(res: dict) -> list[str]:
    """Markdown rows: per setting, validation (rate / oracle, saturation, reduction) and test numbers."""
    lines = ["| setting | validation: rate / oracle x / y / psi | saturation x / y / psi | paired median reduction "
             "x / y | test: control rate x / y / psi | saturation x / y / psi | paired median reduction x / y / psi "
             "(n) | LRL tracked / lost / diverged |", "|---|---|---|---|---|---|---|---|"]
    for s in res["settings"]:
        v, t = s["validation"], s["test"]
        lrl = t["all"]["LRL"]
        name = f"{s['method']} {s['weight']:g}" + (" **(chosen)**" if (s["method"], s["weight"]) == (
            res["chosen"]["method"], res["chosen"]["weight"]) else "")
        lines.append(f"| {name} | " + " / ".join(f"{v['rate_over_oracle'][a]:.2f}" for a in ("x", "y", "psi"))
                     + " | " + " / ".join(f"{v['saturation_fraction'][a]:.3f}" for a in ("x", "y", "psi"))
                     + " | " + " / ".join(f"{100 * v['reduction_median'][a]:.1f}%" for a in ("x", "y"))
                     + " | " + " / ".join(f"{lrl['control_rate'][a]:.4g}" for a in ("x", "y", "psi"))
                     + " | " + " / ".join(f"{lrl['saturation_fraction'][a]:.3f}" for a in ("x", "y", "psi"))
                     + " | " + " / ".join("n/a" if t["reduction_median"][a] is None else
                                          f"{100 * t['reduction_median'][a]:.1f}%" for a in ("x", "y", "psi"))
                     + f" ({t['n']}) | " + " / ".join(str(lrl["outcomes"][o]) for o in
                                                     ("tracked", "heading_lost", "diverged")) + " |")
    base = res["settings"][0]["test"]["all"]
    for name in ("L", "retuned", "oracle"):
        s = base[name]
        lines.append(f"| {name} (no compensator) | | | | " + " / ".join(f"{s['control_rate'][a]:.4g}"
                                                                       for a in ("x", "y", "psi"))
                     + " | 0 | | " + " / ".join(str(s["outcomes"][o]) for o in
                                                ("tracked", "heading_lost", "diverged")) + " |")
    return lines


def markdown(res: dict) -> str:
    """The report."""
    c = res["chosen"]
    lines = report.header(
        "Smooth compensation: smoothing method x weight", res["command"],
        f"Wall time {res['wall_s']['total']:.0f} s (sweep {res['wall_s']['sweep']:.0f} s on {res['devices']} "
        f"devices); seeds {res['seeds']}; every member is the unsmoothed `{res['preset']}` preset with one smoothing "
        "setting.", prov=res.get(report.KEY))
    lines += [f"Choice, on the validation streams only: {res['criterion']}. Chosen: **{c['method']} "
             f"{c['weight']:g}**: on validation it {'meets' if c['meets_bounds'] else 'does NOT meet'} the rate and "
             f"saturation bounds and {'meets' if c['meets_reduction'] else 'does NOT meet'} the reduction. The "
             "test columns are reported, never chosen on; test numbers are pooled over the seeds, paired against L "
             "on the scenarios neither diverged on. Per-member validation rows (seed by seed) are in the JSON "
             "(`members`).", ""]
    lines += table(res)
    lines += ["", "Figures: " + ", ".join(f"`{f}`" for f in res["figures"]), ""]
    return report.document(lines)


if __name__ == "__main__":
    raise SystemExit(main())
