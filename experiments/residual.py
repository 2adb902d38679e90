"""Residual TD3 sized to its base law, on the disturbance observer and on the actuator-aware design, in the paper
scenario and the realistic one.

    python experiments/residual.py [--seeds 940-942] [--eval-rollouts 256] [--tune-rollouts 256]
                                   [--scenarios paper,realistic] [--budgets 2] [--ablations NAME,...] [--tiny]
                                   [--out experiments/results] [--compile-cache DIR|off]

Per scenario (`auvjax.scenarios`), on top of the default `paper` preset:
1. The classical designs, each tuned on the VALIDATION stream of the first seed over a grid (the fewest non-tracked
   rollouts, then the lowest geometric mean over x, y, psi of the median MSE, as `baselines.py` scores): `dob`
   (bandwidth x k1 = kv); where the scenario's thrusters lag, `dob+lead` (the same with the lead inversion of the
   lag, `--actuator lead` at the scenario's time constant, and the lead's rate filter in the grid); where its
   sensors are noisy, each of those with the navigation filter (`+kf`, `--navigation kalman`). The strongest
   classical design is the best of them by the same score, on validation.
2. `dob (lag-free)`, a reference row: the chosen dob on the same scenarios with the thrust lag removed (the room
   the lag leaves, not a competitor); only where the scenario has a lag.
3. Residual TD3 (the preset's budget, 3+ seeds in one vmapped program, each on its train stream) on `dob` and on the
   strongest classical design, with each ablation step, cumulative: `default` (today's residual: action scale
   300 / 800 / 40 N, the reward as is), `scale` (the action scale twice the base's 99th-percentile error force,
   `--scale-from-base 2`), `scale+reward` (the reward normalised to the base's error, `--reward-from-base`),
   `scale+reward+actuator` (the law's thrust estimate tau_hat and the observer's d_hat in the observation),
   `scale+reward+actuator+history` (the last 4 observations stacked, `--obs-history 4`: 0.4 s, twice the thrust
   lag), `scale+reward+actuator+history+rate` (the reward's rate penalty sized to the base, `--rate-from-base`:
   a compensation changing as fast as the base's command costs as much as the base's error),
   `scale+reward+actuator+lowpass` (a branch off `scale+reward+actuator`, not after history: the compensator's
   output through a first-order low-pass of 0.1 s, `--comp-lowpass 0.1`, half the lag). The sizes are read
   off the base on the first seed's validation stream (`auvjax.residual`). `--ablations` runs a subset of the
   steps (in this order, whatever order it names them in).
4. The chosen setup per base, on VALIDATION only (each seed's actor on its own validation stream, paired with the
   base): among the setups whose control rate is at most 1.2x the base's on every axis and that lose no more
   rollouts (heading_lost + diverged) than the base, the lowest geometric mean over x, y, psi of the paired median
   MSE ratio to the base; if none is within those bounds, the lowest ratio anyway (the report says so). The chosen
   setup on `dob` is retrained with each budget multiple of --budgets (episodes x m), reported, never chosen.
5. Every row on the TEST stream of every seed (the same scenarios for every row), pooled over seeds; learned rows
   paired with their own base (a scenario that diverged under either is left out of that pair).
Writes residual.md, residual.json and residual_pareto.png into --out (checked writable before any work).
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
import numpy as np  # noqa: E402

from baselines import FAMILIES, run_cells, tune_grid, uniform  # noqa: E402
from common import (add_scenario_study_flags, pareto_figure, pool, resolve_scenario_study_flags,  # noqa: E402
                    run_study, train_seeds)

from auvjax import cli, report, sharding  # noqa: E402
from auvjax.closed_loop import SimConfig  # noqa: E402
from auvjax.config import apply_updates, config_fields, field_paths  # noqa: E402
from auvjax.evaluation import eval_sim, learned_rollout  # noqa: E402
from auvjax.metrics import AXES  # noqa: E402
from auvjax.outcomes import OUTCOMES  # noqa: E402
from auvjax.residual import size_to_base  # noqa: E402
from auvjax.rollout import per_axis_text  # noqa: E402
from auvjax.scenarios import SCENARIOS, with_scenario  # noqa: E402
from auvjax.stats import paired, ratio_stats, summarize  # noqa: E402
from auvjax.streams import stream_key  # noqa: E402
from auvjax.train import preset_config  # noqa: E402
from auvjax.trainer import TrainConfig  # noqa: E402

PROG = "python experiments/residual.py"
SCALE = 2.0  # the action scale's multiple of the base's 99th-percentile error force
ABLATIONS = {  # cumulative steps: name -> field overrides of the training config
    "default": {},
    "scale": {"scale_from_base": SCALE},
    "scale+reward": {"scale_from_base": SCALE, "reward_from_base": True},
    "scale+reward+actuator": {"scale_from_base": SCALE, "reward_from_base": True, "estimate_actuator": True,
                              "estimate_disturbance": True},
}
HISTORY = 4  # samples of observation history: 0.4 s, twice the realistic thrust lag (0.2 s), four noisy fixes
ABLATIONS["scale+reward+actuator+history"] = {**ABLATIONS["scale+reward+actuator"], "obs_history": HISTORY}
ABLATIONS["scale+reward+actuator+history+rate"] = {**ABLATIONS["scale+reward+actuator+history"],
                                                   "rate_from_base": True}
LOWPASS = 0.1  # the compensator's low-pass time constant [s]: half the realistic thrust lag
ABLATIONS["scale+reward+actuator+lowpass"] = {**ABLATIONS["scale+reward+actuator"], "comp_lowpass": LOWPASS}
LEAD_FILTERS = (0.0, 0.05, 0.1, 0.2)  # the lead's rate filter [s]: none to a cut-off near the lag's
RATE_BOUND = 1.2  # the goal's bound on the control rate, over the base's


def parse(argv) -> argparse.Namespace:
    """Command-line options."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    add_scenario_study_flags(p, "940-942", "940", "test- and validation-stream")
    p.add_argument("--budgets", default="2", help="comma list of budget multiples (integers 2 to 16) for the "
                   "chosen setup on dob, or 'none' [2]")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="change a config field of every scenario (repeatable; a diagnostic, e.g. sensor_noise=false: "
                   "the scenario without its sensor noise), parsed as its flag is")
    p.add_argument("--ablations", default=",".join(ABLATIONS), metavar="NAME,...",
                   help=f"comma list of the ablation steps to run, of {', '.join(ABLATIONS)} [all]")
    p.add_argument("--tiny", action="store_true", help="smoke-test size: the `tiny` preset, short horizons")
    p.add_argument("--out", default="experiments/results",
                   help="output folder, checked writable before any work [experiments/results]")
    cli.add_compile_cache_flag(p)
    args = p.parse_args(argv)
    resolve_scenario_study_flags(p, args, "940-942", "940")
    try:
        budgets = [] if args.budgets == "none" else [int(b) for b in args.budgets.split(",")]
    except ValueError:
        budgets = [0]
    if any(not 2 <= b <= 16 for b in budgets) or len(set(budgets)) != len(budgets):
        p.error(f"argument --budgets: expected distinct integers 2 to 16 or 'none', got {args.budgets!r}")
    args.budgets = budgets
    names = args.ablations.split(",")
    if any(n not in ABLATIONS for n in names) or len(set(names)) != len(names):
        p.error(f"argument --ablations: expected distinct names of {', '.join(ABLATIONS)}, got {args.ablations!r}")
    args.ablations = [n for n in ABLATIONS if n in names]
    args.set = parse_sets(p, args.set)
    return args


def parse_sets(p: argparse.ArgumentParser, items: list[str]) -> dict:
    """{field: value} of the --set items, each value parsed and bounded as its flag is (one line and exit 2 else)."""
    base = preset_config("paper")
    fields = {f.name: (f, default) for _, f, default in config_fields(base)}
    out = {}
    for item in items:
        name, _, text = item.partition("=")
        if name not in fields or not text:
            p.error(f"argument --set: expected FIELD=VALUE with a config field name, got {item!r}")
        f, default = fields[name]
        try:
            out[name] = cli.value_parser(default, dict(f.metadata))(text)
        except argparse.ArgumentTypeError as err:
            p.error(f"argument --set: {name}: {err}")
        choices = f.metadata.get("choices")
        if choices and out[name] not in choices:
            p.error(f"argument --set: {name}: must be one of {', '.join(choices)}, got {text!r}")
    return out


def scenario_config(name: str, tiny: bool) -> TrainConfig:
    """The default preset (or `tiny` with the default's observation, its steady window from half its horizon) in the
    scenario."""
    cfg = with_scenario(preset_config("tiny" if tiny else "paper"), name)
    if tiny:
        env = cfg.env.replace(observation="extended", sim=cfg.env.sim.replace(steady_t0=0.5 * cfg.eval_horizon))
        cfg = cfg.replace(env=env)
    return cfg


def with_fields(cfg, values: dict):
    """`cfg` with fields set by name (names are unique across the nested config)."""
    paths = field_paths(cfg)
    return apply_updates(cfg, {paths[k]: v for k, v in values.items()})


def designs(sim: SimConfig) -> dict:
    """Classical design name -> (SimConfig carrying its static choices, grid of traced cells): dob; with the lead
    where the thrusters lag; each of those with the navigation filter where the sensors are noisy."""
    dob = FAMILIES["dob"][1]
    out = {"dob": (sim.replace(controller=sim.controller.replace(controller="dob")), dob)}
    lag = sim.plant.thrust_lag
    if lag > 0:
        lead = sim.replace(controller=sim.controller.replace(controller="dob", actuator="lead", lag_hat=(lag,) * 3))
        out["dob+lead"] = (lead, [{**c, "lead_filter": f} for c, f in itertools.product(dob, LEAD_FILTERS)])
    if sim.sensors.sensor_noise:
        out.update({f"{name}+kf": (dsim.replace(nav=dsim.nav.replace(navigation="kalman")), grid)
                    for name, (dsim, grid) in list(out.items())})
    return out


def tune(sim: SimConfig, seed: int, n: int, mesh) -> dict:
    """Each design's grid on the seed's VALIDATION stream, its chosen cell, and the strongest design."""
    key = stream_key(seed, "validation")
    out = {}
    for name, (dsim, grid) in designs(sim).items():
        i, _, scores = tune_grid(dsim, dsim.controller.controller, grid, key, n, mesh)
        out[name] = {"chosen": grid[i], "score": list(scores[i])}
    best = min(out, key=lambda f: tuple(out[f]["score"]))
    return {"designs": out, "best": best, "key": f"stream_key({seed}, 'validation')", "rollouts": n}


def design_sim(sim: SimConfig, name: str, cell: dict) -> SimConfig:
    """A classical design with its chosen cell."""
    dsim = designs(sim)[name][0]
    return dsim.replace(controller=dsim.controller.replace(**uniform(cell)))


def classical_runs(sim: SimConfig, keys: list, n: int, mesh) -> list[tuple]:
    """(per_rollout, diverged) of one design (its cell already in `sim`) for each key."""
    return run_cells(sim, sim.controller.controller, [{}] * len(keys), keys, n, mesh)


def train_setup(cfg: TrainConfig, seeds: list[int]) -> tuple[list, dict]:
    """Per-seed actor parameters trained on the base `cfg` (sized to it on the first seed's validation stream)."""
    cfg, sizing = size_to_base(cfg, seeds[0], cfg.eval_rollouts)
    t = time.perf_counter()
    state, metrics = train_seeds(cfg, seeds)
    skipped = int(np.sum(np.asarray(jax.device_get(metrics["skipped_updates"]))))
    actors = [jax.tree.map(lambda x, i=i: x[i], state.agent.actor_params) for i in range(len(seeds))]
    return actors, {"config": cfg, "sizing": sizing, "train_s": time.perf_counter() - t, "skipped_updates": skipped}


def learned_runs(cfg: TrainConfig, actors: list, streams: list[list], n: int, mesh) -> list[list[tuple]]:
    """Per list of keys in `streams` (one key per seed), the (per_rollout, diverged) of the residual `cfg` with each
    seed's actor on that seed's key: one compiled rollout for all of them."""
    run = jax.jit(learned_rollout(cfg.env, cfg.td3, eval_sim(cfg.env, cfg.eval_horizon), n, mesh=mesh))
    return [[jax.device_get(run(k, a)[:2]) for k, a in zip(keys, actors)] for keys in streams]


def per_seed_ratios(base_runs: list, runs: list) -> list[dict]:
    """Per seed (in seed order) the paired median MSE ratio of a residual to its base over that seed's scenarios
    (those neither diverged on)."""
    out = []
    for (base_per, base_div), (per, div) in zip(base_runs, runs):
        keep = ~(np.asarray(base_div, bool) | np.asarray(div, bool))
        out.append(ratio_stats(base_per, per, keep)["ratio"]["median"])
    return out


def vs_base(base_runs: list, runs: list) -> dict:
    """Pooled paired comparison of a residual with its base: ratio medians, both summaries over the kept scenarios,
    and the residual's summary over all of its own."""
    pooled = pool(runs)
    pair = paired({"base": pool(base_runs), "row": pooled}, base="base")
    return {"ratio": pair["vs_base"]["row"]["ratio"]["median"], "base": pair["summaries"]["base"],
            "row": pair["summaries"]["row"], "n": pair["n"], "row_all": summarize(*pooled)}


def geo(block: dict) -> float:
    """Geometric mean over x, y, psi (inf where undefined)."""
    vals = [block[a] for a in AXES]
    return math.inf if any(v is None or v <= 0 for v in vals) else math.exp(sum(math.log(v) for v in vals) / 3)


def lost(s: dict) -> int:
    """Rollouts not tracked."""
    return s["outcomes"]["heading_lost"] + s["outcomes"]["diverged"]


def within_bounds(cmp: dict) -> bool:
    """Control rate at most RATE_BOUND x the base's on every axis, and no more lost rollouts than the base."""
    rate = all(cmp["row"]["control_rate"][a] <= RATE_BOUND * cmp["base"]["control_rate"][a] for a in AXES)
    return rate and lost(cmp["row"]) <= lost(cmp["base"])


def choose(validation: dict) -> tuple[str, bool]:
    """The chosen ablation (lowest geometric-mean paired ratio among those within bounds) and whether any was."""
    ok = [k for k, v in validation.items() if within_bounds(v)]
    pool_ = ok or list(validation)
    return min(pool_, key=lambda k: geo(validation[k]["ratio"])), bool(ok)


def row(controller: str, base, ablation, s: dict, ratio=None, chosen=False, reference=False, **extra) -> dict:
    """One machine-read row."""
    return {"controller": controller, "base": base, "reference": reference, "ablation": ablation,
            "mse_median": s["mse_median"], "mse_q25": s["mse_q25"], "mse_q75": s["mse_q75"],
            "control_rate": s["control_rate"], "saturation": s["sat_frac"], "outcomes": s["outcomes"],
            "num_rollouts": s["num_rollouts"], "paired_ratio_to_base": ratio, "chosen": chosen, **extra}


def scenario_study(name: str, args) -> dict:
    """Tune, train, choose and evaluate every row of one scenario."""
    cfg = with_fields(scenario_config(name, args.tiny), args.set)
    cfg = cfg.replace(eval_rollouts=args.eval_rollouts)
    sim = eval_sim(cfg.env, cfg.eval_horizon)
    mesh = sharding.rollout_mesh(args.eval_rollouts, 1)
    t = time.perf_counter()
    tuning = tune(sim, args.seeds[0], args.tune_rollouts, sharding.rollout_mesh(args.tune_rollouts, 1))
    say = lambda text: print(f"[{name} {time.perf_counter() - t:.0f} s] {text}", file=sys.stderr, flush=True)
    say("tuned on validation: " + ", ".join(f"{k} {v['chosen']}" for k, v in tuning["designs"].items())
        + f"; strongest {tuning['best']}")
    test = [stream_key(s, "test") for s in args.seeds]
    val = [stream_key(s, "validation") for s in args.seeds]
    bases = list(dict.fromkeys(["dob", tuning["best"]]))
    base_sims = {b: design_sim(sim, b, tuning["designs"][b]["chosen"]) for b in tuning["designs"]}
    runs = {b: classical_runs(base_sims[b], test, args.eval_rollouts, mesh) for b in base_sims}
    rows = [row(b, None, None, summarize(*pool(runs[b]))) for b in base_sims]
    if sim.plant.thrust_lag > 0:
        free = base_sims["dob"].replace(plant=base_sims["dob"].plant.replace(thrust_lag=0.0))
        rows.append(row("dob (lag-free)", None, None, summarize(*pool(classical_runs(free, test, args.eval_rollouts,
                                                                                     mesh))),
                        reference=True))
    training = {}
    for b in bases:
        base_cfg = cfg.replace(env=cfg.env.replace(sim=cfg.env.sim.replace(controller=base_sims[b].controller)))
        base_val = classical_runs(base_sims[b], val, args.eval_rollouts, mesh)
        trained, validation = {}, {}
        for ab in args.ablations:
            actors, info = train_setup(with_fields(base_cfg, ABLATIONS[ab]), args.seeds)
            val_runs, test_runs = learned_runs(info["config"], actors, [val, test], args.eval_rollouts, mesh)
            trained[ab] = (info, test_runs)  # the test runs are only reported, never read by the choice
            validation[ab] = vs_base(base_val, val_runs)
            say(f"{b} + {ab}: trained in {info['train_s']:.0f} s; validation ratio "
                f"{per_axis_text(validation[ab]['ratio'], '.3g')}")
        chosen, bounded = choose(validation)
        budget = {}
        if b == "dob":
            for m in args.budgets:
                c = with_fields(base_cfg, {**ABLATIONS[chosen], "episodes": base_cfg.episodes * m})
                actors, info = train_setup(c, args.seeds)
                budget[f"{chosen} x{m} budget"] = info, learned_runs(info["config"], actors, [test],
                                                                     args.eval_rollouts, mesh)[0]
                say(f"{b} + {chosen} x{m}: trained in {info['train_s']:.0f} s")
        for ab, (info, test_runs) in {**trained, **budget}.items():
            cmp = vs_base(runs[b], test_runs)
            rows.append(row(f"{b} + residual", b, ab, cmp["row_all"], ratio=cmp["ratio"], chosen=ab == chosen,
                            validation_ratio=validation[ab]["ratio"] if ab in validation else None,
                            paired_n=cmp["n"], paired_ratio_per_seed=per_seed_ratios(runs[b], test_runs)))
            training[f"{b} + {ab}"] = {"train_s": info["train_s"], "skipped_updates": info["skipped_updates"],
                                       "sizing": info["sizing"], "action_scale": list(info["config"].env.action_scale),
                                       "q_weight": list(info["config"].env.q_weight),
                                       "rate_weight": info["config"].env.rate_weight,
                                       "obs_history": info["config"].env.obs_history,
                                       "episodes": info["config"].episodes}
        training[f"{b} chosen"] = {"ablation": chosen, "within_bounds": bounded}
    return {"rows": rows, "tuning": tuning, "training": training, "overrides": {**SCENARIOS[name], **args.set},
            "eval_horizon": cfg.eval_horizon, "goals": goals(rows, tuning["best"])}


def goals(rows: list[dict], best: str) -> dict:
    """The issue's goals read off the test rows: the chosen residual's paired reduction on dob and on the strongest
    design, its control rate over the base's, its lost rollouts against the base's."""
    classical = {r["controller"]: r for r in rows if r["base"] is None and not r["reference"]}
    out = {}
    for b in dict.fromkeys(["dob", best]):
        r = next(x for x in rows if x["base"] == b and x["chosen"])
        out[b] = {"ablation": r["ablation"], "reduction_median": {a: 1.0 - r["paired_ratio_to_base"][a]
                                                                   for a in AXES},
                  "ratio_at_most_1": all(r["paired_ratio_to_base"][a] <= 1.0 for a in AXES),
                  "control_rate_ratio": {a: r["control_rate"][a] / classical[b]["control_rate"][a] for a in AXES},
                  "lost": lost(r), "base_lost": lost(classical[b])}
    return out


def pareto_plot(res: dict, path: Path) -> None:
    """Median MSE against control rate per axis and scenario, every row a point (squares classical, the triangle
    the lag-free reference, dots residuals, outlined where chosen on validation)."""
    def style(row):
        kind = "reference" if row["reference"] else "classical" if row["base"] is None else "learned"
        keywords = {"marker": {"reference": "^", "classical": "s", "learned": "o"}[kind],
                    "color": {"reference": "C2", "classical": "C0", "learned": "C1"}[kind],
                    "s": 40 if row["chosen"] else 22, "edgecolors": "k" if row["chosen"] else "none"}
        return keywords, row["controller"] if row["base"] is None else f"{row['base']}: {row['ablation']}"

    pareto_figure(res, path, style, "test streams: squares classical, triangle the lag-free reference, dots residual "
                  "TD3 (outlined: chosen on validation)")


def _three(block, spec: str) -> str:
    return "n/a" if block is None or any(block[a] is None for a in AXES) else per_axis_text(block, spec)


def table(scen: dict) -> list[str]:
    """One scenario's rows."""
    return report.table(
        ["row", "ablation", "chosen", "tracked / heading_lost / diverged", "median MSE x / y / psi",
         "control rate x / y / psi", "paired median ratio to its base x / y / psi"],
        ([r["controller"] + (" (reference)" if r["reference"] else ""), r["ablation"] or "-",
          "**yes**" if r["chosen"] else "-", " / ".join(str(r["outcomes"][o]) for o in OUTCOMES),
          _three(r["mse_median"], ".3g"), _three(r["control_rate"], ".4g"), _three(r["paired_ratio_to_base"], ".3g")]
         for r in scen["rows"]))


def markdown(res: dict) -> str:
    """The report."""
    lines = report.header(
        "Residual TD3 sized to its base", res["command"],
        f"Wall time {res['wall_s']:.0f} s, JAX backend `{res['backend']}`. Seeds {res['seeds']} (fresh), "
        f"{res['eval_rollouts']} test rollouts per seed and row, the same scenarios for every row. Tuning, sizing and "
        "the choice of each base's residual used validation streams only; the test streams are only reported. MSE "
        "in m² (x, y) and rad² (psi), medians over non-diverged rollouts pooled over seeds; control rate mean "
        "|dtau|/T in N/s, N/s, N m/s; a residual's ratio is the median of its per-scenario MSE ratios to its own "
        "base, paired.", prov=res.get(report.KEY))
    for name, scen in res["scenarios"].items():
        lines += [f"## Scenario `{name}`", "", f"Overrides of the paper preset: `{scen['overrides'] or 'none'}`.", ""]
        lines += table(scen)
        t = scen["tuning"]
        lines += ["", "Chosen on validation: " + "; ".join(f"{k}: {v['chosen']}" for k, v in t["designs"].items())
                  + f"; strongest classical design: **{t['best']}**.", ""]
        for b, g in scen["goals"].items():
            red = g["reduction_median"]
            lines.append(f"- Residual on `{b}` (chosen: `{g['ablation']}`): paired median reduction x "
                         f"{100 * red['x']:.1f}%, y {100 * red['y']:.1f}%, psi {100 * red['psi']:.1f}%; control "
                         "rate " + " / ".join(f"{g['control_rate_ratio'][a]:.2f}x" for a in AXES)
                         + f" of the base; lost rollouts {g['lost']} (base {g['base_lost']}); ratio at most 1 on "
                         f"every axis: **{'yes' if g['ratio_at_most_1'] else 'no'}**.")
        lines += ["", "Per seed (in seed order), each residual's paired median MSE ratio to its base in x / y / psi:",
                  ""]
        lines += [f"- `{r['controller']}` `{r['ablation']}`: "
                  + "; ".join(_three(q, ".3g") for q in r["paired_ratio_per_seed"])
                  for r in scen["rows"] if r.get("paired_ratio_per_seed")]
        lines.append("")
    lines += ["Figure: `residual_pareto.png` (median MSE against control rate, per axis and scenario)."]
    return report.document(lines)


def main(argv=None) -> int:
    """Run every scenario's study; write residual.md, .json and the Pareto plot."""
    args = parse(sys.argv[1:] if argv is None else argv)
    body = lambda: {"eval_rollouts": args.eval_rollouts,
                    "scenarios": {name: scenario_study(name, args) for name in args.scenarios}}
    res, out = run_study(PROG, args, "residual", body, markdown)
    with cli.writing(PROG, "--out", out):
        pareto_plot(res, out / "residual_pareto.png")
    for name, scen in res["scenarios"].items():
        print(f"## {name}\n" + "\n".join(table(scen)))
    print(f"wall time {res['wall_s']:.0f} s; wrote {out}/residual.md, .json, residual_pareto.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
