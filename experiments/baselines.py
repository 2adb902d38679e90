"""Strong classical baselines, and residual TD3 on each of them, in the paper scenario and the realistic one.

    python experiments/baselines.py [--seeds 300-302] [--eval-rollouts 256] [--tune-rollouts 256] [--tiny]
                                    [--scenarios paper,realistic] [--bases nominal,tuned,dob,smc|best]
                                    [--out experiments/results] [--devices K]
                                    [--compile-cache DIR|off]

Per scenario (`auvjax.scenarios`): the classical families tuned (backstepping with k1, kv from a grid), dob
(disturbance-observer backstepping: bandwidth and k1 = kv from a grid) and smc (sliding mode with a boundary layer:
width and k1 = kv from a grid) are each tuned on the VALIDATION stream of the first seed (fewest non-tracked
rollouts, then the lowest geometric mean over x, y, psi of the median MSE); the best of the three by the same score,
again on validation only, is the strongest classical baseline. Then TD3 is trained (the scenario's preset, its
default budget) on top of each base of --bases (nominal, tuned, dob, smc; `best`: the strongest classical baseline
chosen on validation) for every seed, each on its train stream, in one
vmapped program per base. Every row (L, tuned L at several gains, the three tuned families, the oracle, LRL on each
base) is evaluated on the TEST stream of every seed, on the same scenarios, and compared paired against the
strongest classical baseline: a scenario that diverged under any row is left out for all. Writes baselines.md,
baselines.json and baselines_pareto.png into --out (checked writable before any work).
"""
from __future__ import annotations

import argparse
import itertools
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from common import (add_scenario_study_flags, command_line, grid_rollouts, pareto_figure, pool,  # noqa: E402
                    resolve_scenario_study_flags, split_cells, stack_keys, train_seeds)
from paper_table1 import experiment_config  # noqa: E402

from auvjax import cli, report, sharding  # noqa: E402
from auvjax.closed_loop import SimConfig  # noqa: E402
from auvjax.evaluation import eval_sim, learned_rollout  # noqa: E402
from auvjax.metrics import AXES  # noqa: E402
from auvjax.outcomes import OUTCOMES  # noqa: E402
from auvjax.rollout import per_axis_text  # noqa: E402
from auvjax.scenarios import SCENARIOS, with_scenario  # noqa: E402
from auvjax.stats import paired, summarize  # noqa: E402
from auvjax.streams import stream_key  # noqa: E402
from auvjax.trainer import TrainConfig  # noqa: E402

PROG = "python experiments/baselines.py"
GAINS = (1.0, 2.0, 4.0, 8.0)
# family -> (controller kind, grid of traced ControllerConfig fields, the same value on all three axes)
FAMILIES = {
    "tuned": ("nominal", [{"k1": k1, "kv": kv} for k1, kv in itertools.product(GAINS, GAINS)]),
    "dob": ("dob", [{"dob_bandwidth": bw, "k1": k, "kv": k} for bw, k in itertools.product((1.0, 3.0, 10.0, 30.0),
                                                                                         GAINS[:3])]),
    "smc": ("smc", [{"smc_width": w, "k1": k, "kv": k} for w, k in itertools.product((0.05, 0.1, 0.2, 0.5, 1.0),
                                                                                    GAINS[:3])]),
}
CURVE = (2.0, 4.0, 8.0)  # tuned L at several gains k1 = kv (the Pareto plot's classical front)
BASES = ("nominal", "tuned", "dob", "smc")  # what TD3 is trained on top of


def parse(argv) -> argparse.Namespace:
    """Command-line options."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    add_scenario_study_flags(p, "300-302", "300", "test-stream")
    p.add_argument("--bases", default=",".join(BASES),
                   help=f"comma list of the bases TD3 is trained on, out of {', '.join(BASES)} or best (the strongest "
                   f"classical baseline chosen on validation) [{','.join(BASES)}]")
    p.add_argument("--tiny", action="store_true", help="smoke-test size: the `tiny` preset, short horizons")
    p.add_argument("--out", default="experiments/results",
                   help="output folder, checked writable before any work [experiments/results]")
    cli.add_devices_flag(p, what="--eval-rollouts and --tune-rollouts (the seeds are padded)")
    cli.add_compile_cache_flag(p)
    args = p.parse_args(argv)
    resolve_scenario_study_flags(p, args, "300-302", "300")
    bases = args.bases.split(",")
    if not bases or any(b not in BASES + ("best",) for b in bases) or len(set(bases)) != len(bases):
        p.error(f"argument --bases: expected distinct names out of {', '.join(BASES)}, best, got {args.bases!r}")
    args.bases = bases
    return args


def uniform(cell: dict) -> dict:
    """A grid cell {field: value} as ControllerConfig values, the same on all three axes."""
    return {k: (float(v),) * 3 for k, v in cell.items()}


def score(s: dict) -> tuple:
    """Selection score, lower is better: non-tracked rollouts, then the geometric mean of the median MSE per axis."""
    med = s["mse_median"]
    lost = s["outcomes"]["diverged"] + s["outcomes"]["heading_lost"]
    if any(med[a] is None or med[a] <= 0 for a in AXES):
        return lost, math.inf
    return lost, math.exp(sum(math.log(med[a]) for a in AXES) / 3)


def run_cells(sim: SimConfig, kind: str, cells: list[dict], keys: list, n: int, mesh) -> list[tuple]:
    """(per_rollout, diverged) of the law `kind` for each (cell, key) pair, in one vmapped program."""
    arrays = {k: jnp.asarray([uniform(c)[k] for c in cells], jnp.float32) for k in cells[0]}
    base = sim.replace(controller=sim.controller.replace(controller=kind))
    sim_of = lambda cell: base.replace(controller=base.controller.replace(**cell))
    return split_cells(*grid_rollouts(sim_of, n, mesh=mesh)(arrays, stack_keys(keys)))


def tune_grid(sim: SimConfig, kind: str, grid: list[dict], key, n: int, mesh) -> tuple[int, list, list]:
    """The law `kind` over `grid` on `key`'s scenarios: the index of the lowest `score`, and every cell's summary
    and score."""
    summaries = [summarize(*r) for r in run_cells(sim, kind, grid, [key] * len(grid), n, mesh)]
    scores = [score(s) for s in summaries]
    return min(range(len(grid)), key=lambda j: scores[j]), summaries, scores


def tune(sim: SimConfig, seed: int, n: int, mesh) -> dict:
    """Each family's grid on the seed's VALIDATION stream; its chosen cell; and the best family (all by `score`)."""
    key = stream_key(seed, "validation")
    out = {}
    for family, (kind, grid) in FAMILIES.items():
        i, summaries, scores = tune_grid(sim, kind, grid, key, n, mesh)
        out[family] = {"kind": kind, "chosen": grid[i], "score": list(scores[i]),
                       "grid": [{**c, "score": list(sc), "outcomes": s["outcomes"], "mse_median": s["mse_median"],
                                 "control_rate": s["control_rate"]} for c, sc, s in zip(grid, scores, summaries)]}
    best = min(FAMILIES, key=lambda f: tuple(out[f]["score"]))
    return {"families": out, "best": best, "key": f"stream_key({seed}, 'validation')", "rollouts": n,
            "criterion": "fewest diverged plus heading-lost rollouts, then the lowest geometric mean over x, y, psi "
                         "of the median MSE (whole horizon)"}


def classical_rows(tuning: dict) -> dict:
    """Row name -> (controller kind, cell): L, tuned L at several gains, the three tuned families, the oracle."""
    rows = {"L": ("nominal", {"k1": 1.0, "kv": 1.0})}
    rows.update({f"L k1=kv={g:g}": ("nominal", {"k1": g, "kv": g}) for g in CURVE})
    rows.update({f: (t["kind"], t["chosen"]) for f, t in tuning["families"].items()})
    rows["oracle"] = ("oracle", {"k1": 1.0, "kv": 1.0})
    return rows


def base_controller(sim: SimConfig, base: str, tuning: dict):
    """The ControllerConfig TD3 sits on: the paper's nominal law, or one tuned family."""
    if base == "nominal":
        return sim.controller.replace(controller="nominal")
    fam = tuning["families"][base]
    return sim.controller.replace(controller=fam["kind"], **uniform(fam["chosen"]))


def learned(cfg: TrainConfig, ctl, seeds: list[int], n: int, devices: int, mesh) -> tuple[list[tuple], dict]:
    """Train TD3 on the base `ctl` for every seed (one program), evaluate each seed's actor on its test stream."""
    cfg = cfg.replace(env=cfg.env.replace(sim=cfg.env.sim.replace(controller=ctl)))
    t = time.perf_counter()
    state, metrics = train_seeds(cfg, seeds, devices)
    train_s = time.perf_counter() - t
    sim = eval_sim(cfg.env, cfg.eval_horizon)
    run = jax.jit(learned_rollout(cfg.env, cfg.td3, sim, n, mesh=mesh))
    runs = []
    for i, seed in enumerate(seeds):
        params = jax.tree.map(lambda x, i=i: x[i], state.agent.actor_params)
        runs.append(jax.device_get(run(stream_key(seed, "test"), params)[:2]))
    skipped = int(np.sum(np.asarray(jax.device_get(metrics["skipped_updates"])))) \
        if "skipped_updates" in metrics else None
    return runs, {"train_s": train_s, "skipped_updates": skipped}


def row_entry(name: str, base, s: dict, vs: dict | None) -> dict:
    """One machine-read row: controller, base, median MSE, control rate, outcomes, and the paired ratio to the
    strongest classical baseline."""
    return {"controller": name, "base": base, "mse_median": s["mse_median"], "mse_q25": s["mse_q25"],
            "mse_q75": s["mse_q75"], "control_rate": s["control_rate"], "saturation": s["sat_frac"],
            "outcomes": s["outcomes"], "num_rollouts": s["num_rollouts"],
            "paired_vs_best": None if vs is None else {"ratio": vs["ratio"], "reduction_median": vs[
                "reduction_median"]}}


def scenario_study(name: str, args, devices: int) -> dict:
    """Tune, train, evaluate and compare every row of one scenario."""
    cfg = with_scenario(experiment_config(args.tiny), name)  # the paper (tiny) preset in this scenario
    sim = eval_sim(cfg.env, cfg.eval_horizon)
    mesh_tune = sharding.rollout_mesh(args.tune_rollouts, devices)
    mesh = sharding.rollout_mesh(args.eval_rollouts, devices)
    t = time.perf_counter()
    tuning = tune(sim, args.seeds[0], args.tune_rollouts, mesh_tune)
    print(f"[{name}] tuned on validation in {time.perf_counter() - t:.0f} s: " + ", ".join(
        f"{f} {t_['chosen']}" for f, t_ in tuning["families"].items()) + f"; best {tuning['best']}",
        file=sys.stderr, flush=True)
    keys = [stream_key(s, "test") for s in args.seeds]
    classical = classical_rows(tuning)
    runs: dict[str, list] = {label: [] for label in classical}
    for kind in dict.fromkeys(k for k, _ in classical.values()):  # one program per law, its rows x seeds vmapped
        labels = [label for label, (k, _) in classical.items() if k == kind]
        cells = [classical[label][1] for label in labels for _ in keys]
        done = run_cells(sim, kind, cells, keys * len(labels), args.eval_rollouts, mesh)
        for j, label in enumerate(labels):
            runs[label] = done[j * len(keys):(j + 1) * len(keys)]
    train_info = {}
    best = tuning["best"]
    for base in dict.fromkeys(best if b == "best" else b for b in args.bases):
        label = f"LRL on {base}"
        runs[label], train_info[base] = learned(cfg, base_controller(sim, base, tuning), args.seeds,
                                                args.eval_rollouts, devices, mesh)
        print(f"[{name}] {label}: trained in {train_info[base]['train_s']:.0f} s", file=sys.stderr, flush=True)
    pooled = {label: pool(r) for label, r in runs.items()}
    pair = paired(pooled, base=best)
    rows = []
    for label in runs:
        s = summarize(*pooled[label])
        base = label.removeprefix("LRL on ") if label.startswith("LRL on ") else None
        rows.append(row_entry(label, base, s, pair["vs_base"].get(label)))
    goal_row = f"LRL on {best}"
    red = pair["vs_base"][goal_row]["reduction_median"]
    rate = {a: pair["summaries"][goal_row]["control_rate"][a] / pair["summaries"][best]["control_rate"][a]
            for a in AXES}
    per_seed = []
    for i, seed in enumerate(args.seeds):
        p = paired({best: runs[best][i], goal_row: runs[goal_row][i]}, base=best)
        per_seed.append({"seed": seed, "n": p["n"], "reduction_median": p["vs_base"][goal_row]["reduction_median"]})
    goal = {"best_classical": best, "row": goal_row, "reduction_median": red, "control_rate_ratio": rate,
            "per_seed": per_seed, "holds": bool(all(red[a] is not None and red[a] >= 0.5 for a in ("x", "y"))
                                                and all(rate[a] <= 1.5 for a in AXES))}
    return {"rows": rows, "tuning": tuning, "paired": {"base": best, "n": pair["n"], "excluded": pair["excluded"],
                                                        "control_rate": {k: v["control_rate"] for k, v in
                                                                         pair["summaries"].items()},
                                                        "mse_median": {k: v["mse_median"] for k, v in
                                                                       pair["summaries"].items()}},
            "goal": goal, "training": train_info, "overrides": SCENARIOS[name], "eval_horizon": cfg.eval_horizon}


def pareto_plot(res: dict, path: Path) -> None:
    """Median MSE against control rate per axis and scenario, every row a point (squares classical, dots LRL)."""
    def style(row):
        learned_row = row["base"] is not None
        return {"marker": "o" if learned_row else "s", "color": "C1" if learned_row else "C0", "s": 28}, \
            row["controller"]

    pareto_figure(res, path, style, "tracking MSE against control rate on the test streams (squares: classical, "
                  "dots: LRL on a base)")


def _three(block: dict, spec: str) -> str:
    return per_axis_text(block, spec) if all(block[a] is not None for a in AXES) else "n/a"


def table(scen: dict) -> list[str]:
    """One scenario's rows: outcomes, median MSE, control rate, paired ratio to the strongest classical baseline."""
    best = scen["goal"]["best_classical"]

    def row(r):
        vs = r["paired_vs_best"]
        return [r["controller"] + (" **(best classical)**" if r["controller"] == best else ""), r["base"] or "-",
                " / ".join(str(r["outcomes"][o]) for o in OUTCOMES), _three(r["mse_median"], ".3g"),
                _three(r["control_rate"], ".4g"), "1 (the base)" if vs is None else _three(vs["ratio"]["median"], ".3g")]

    return report.table(["row", "base", "tracked / heading_lost / diverged", "median MSE x / y / psi",
                         "control rate x / y / psi", f"paired median ratio to {best} x / y / psi"],
                        map(row, scen["rows"]))


def markdown(res: dict) -> str:
    """The report."""
    lines = report.header(
        "Strong baselines and residual TD3 on them", res["command"],
        f"Wall time {res['wall_s']:.0f} s, JAX backend `{res['backend']}`. Seeds {res['seeds']} (fresh), "
        f"{res['eval_rollouts']} test rollouts per seed and row, the same scenarios for every row. Everything "
        "that chooses (the grids, the best classical family) used the first seed's validation stream only; the "
        "test streams are only reported. MSE in m² (x, y) and rad² (psi), control rate mean |dtau|/T in N/s, "
        "N/s, N m/s; medians over non-diverged rollouts pooled over seeds; paired ratios per rollout over the "
        "scenarios no row diverged on.", prov=res.get(report.KEY))
    for name, scen in res["scenarios"].items():
        g = scen["goal"]
        lines += [f"## Scenario `{name}`", "", f"Overrides of the paper preset: `{scen['overrides'] or 'none'}`. "
                  f"Paired over {scen['paired']['n']} scenarios ({scen['paired']['excluded']} left out for "
                  "divergence under some row).", ""] + table(scen)
        fam = scen["tuning"]["families"]
        lines += ["", "Chosen on validation: " + "; ".join(f"{f}: {t['chosen']}" for f, t in fam.items())
                  + f"; strongest classical baseline: **{g['best_classical']}**.", "",
                  f"Goal (residual TD3 on the strongest classical baseline, paired on test): median MSE reduction "
                  f"x {100 * g['reduction_median']['x']:.1f}%, y {100 * g['reduction_median']['y']:.1f}%, psi "
                  f"{100 * g['reduction_median']['psi']:.1f}% (needed: >= 50% on x and y); control rate "
                  + " / ".join(f"{g['control_rate_ratio'][a]:.2f}x" for a in AXES)
                  + f" of the base (allowed: <= 1.5x). **{'Holds' if g['holds'] else 'Does not hold'}.** Per seed "
                  "(x / y): " + ", ".join(f"{p['seed']}: {100 * p['reduction_median']['x']:.0f} / "
                                          f"{100 * p['reduction_median']['y']:.0f}%" for p in g["per_seed"]), ""]
    lines += ["Figure: `baselines_pareto.png` (median MSE against control rate, per axis and scenario)."]
    return report.document(lines)


def main(argv=None) -> int:
    """Run every scenario's study; write baselines.md, .json and the Pareto plot."""
    args = parse(sys.argv[1:] if argv is None else argv)
    t0 = time.perf_counter()
    cli.use_compile_cache(args.compile_cache, PROG)
    devices = cli.split_devices(PROG, args.devices, {"--eval-rollouts": args.eval_rollouts,
                                                     "--tune-rollouts": args.tune_rollouts}, adapt=False)
    out = cli.output_dir(PROG, "--out", args.out)
    scenarios = {name: scenario_study(name, args, devices) for name in args.scenarios}
    res = {"command": command_line(), "backend": jax.default_backend(), "seeds": args.seeds,
           "eval_rollouts": args.eval_rollouts, "streams": {"select": "validation", "report": "test"},
           "scenarios": scenarios, "wall_s": time.perf_counter() - t0}
    with cli.writing(PROG, "--out", out):
        report.write(out / "baselines.json", res, markdown, compact=True)
        pareto_plot(res, out / "baselines_pareto.png")
    for name, scen in scenarios.items():
        print(f"## {name}\n" + "\n".join(table(scen)))
        g = scen["goal"]
        print(f"goal on {name}: reduction x {g['reduction_median']['x']:.3f} y {g['reduction_median']['y']:.3f}, "
              f"rate ratio {g['control_rate_ratio']}, holds {g['holds']}")
    print(f"wall time {time.perf_counter() - t0:.0f} s; wrote {out}/baselines.md, .json, baselines_pareto.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
