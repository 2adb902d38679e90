"""Reproduce the paper's Table 1 (per-axis tracking MSE of L and LRL) across seeds, with stronger baselines.

    python experiments/paper_table1.py [--seeds 100-104] [--eval-rollouts 256] [--tiny] [--out experiments/results]
                                       [--devices K] [--compile-cache DIR|off]

Trains the `paper` preset for the given seeds in ONE program (`jit(vmap(trainer.train))`, each on its seed's train
stream), evaluates every seed on its TEST stream (`streams.stream_key(seed, "test")`, see `evaluate_seeds`) and
writes `paper_table1.md`/`.json` and figures into --out. Rows: L (nominal backstepping), LRL (L + TD3), oracle
(true model and disturbance fed forward), L with (k1, kv) retuned by a grid search on the VALIDATION stream of the
first seed, and TD3 alone (no nominal law, same budget, first seed). Every row is reported with outcome counts,
medians and quartiles, and paired: a scenario that diverged under any of L, LRL, oracle and retuned L is left out
for all of them; the heading-stable regime repeats the paired comparison on the scenarios L tracks. The default
seeds 100-104 were never used while the preset was developed. The first seed's train state (no buffer) is saved to
--out/paper_seed<seed>/ for robustness.py. --out is checked writable before any work.

Devices (`--devices K`, by default the host's cores): the seeds are split over K devices (`jax.shard_map`, padded
to a multiple of K with copies of the last seed that are dropped), and every evaluation batch over the largest
number of them that divides its rollout count; an explicit K must divide --eval-rollouts and --tune-rollouts.
Results equal one device's to float rounding per step (XLA compiles a device's block with its own kernels), which
a long training run may amplify.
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

from common import (METRICS, PAPER_REDUCTION, PAPER_TABLE1, across_seeds, command_line, fmt,  # noqa: E402
                    grid_rollouts, parse_seeds, pct, pool, split_cells, stack_keys, train_seeds)

from auvjax import checkpoint, cli, config, files, report, sharding  # noqa: E402
from auvjax.env import obs_dim  # noqa: E402
from auvjax.evaluation import compare, eval_sim, learned_rollout, oracle_sim, reduction, traces  # noqa: E402
from auvjax.metrics import AXES  # noqa: E402
from auvjax.outcomes import OUTCOMES, TRACKED  # noqa: E402
from auvjax.rollout import make_rollout, per_axis_text  # noqa: E402
from auvjax.stats import mean_ci, paired, summarize  # noqa: E402
from auvjax.streams import stream_key  # noqa: E402
from auvjax.train import preset_config  # noqa: E402
from auvjax.trainer import TrainConfig, make_trainer  # noqa: E402

GAIN_GRID = (0.5, 1.0, 2.0, 4.0, 8.0)  # k1 and kv candidates (the same value on all three axes)
PAIRED = ("L", "LRL", "oracle", "retuned")  # the rows evaluated on the same test scenarios of every seed
TRAIN_METRICS = ("reward", "mse_x", "mse_y", "mse_psi", "critic_loss", "q_mean", "actor_loss", "return",
                 "diverged", "updates")
PROG = "python experiments/paper_table1.py"


def parse(argv) -> argparse.Namespace:
    """Command-line options."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default=None, help="seeds trained in one program: a range A-B or a comma list; "
                   "fresh ones, never used while developing [100-104; --tiny: 100,101]")
    p.add_argument("--eval-rollouts", type=cli.bounded(int, 1, 1 << 20), default=None,
                   help="test-stream rollouts per seed and controller (1 to 1048576) [256; --tiny: 4]")
    p.add_argument("--tune-rollouts", type=cli.bounded(int, 1, 1 << 20), default=None,
                   help="rollouts per gain pair in the retuning search (1 to 1048576) [128; --tiny: 4]")
    p.add_argument("--tiny", action="store_true", help="smoke-test size: the `tiny` preset, short horizons")
    p.add_argument("--out", default="experiments/results",
                   help="output folder, checked writable before any work [experiments/results]")
    p.add_argument("--no-td3-alone", action="store_true", help="skip the TD3-alone (controller none) row")
    p.add_argument("--render-only", action="store_true",
                   help="only rewrite paper_table1.md (and print the table) from the paper_table1.json in --out")
    cli.add_devices_flag(p, what="--eval-rollouts and --tune-rollouts (the seeds are padded)")
    cli.add_compile_cache_flag(p)
    args = p.parse_args(argv)
    args.seeds = parse_seeds(p, args.seeds or ("100,101" if args.tiny else "100-104"))
    args.eval_rollouts = args.eval_rollouts or (4 if args.tiny else 256)
    args.tune_rollouts = args.tune_rollouts or (4 if args.tiny else 128)
    return args


def experiment_config(tiny: bool) -> TrainConfig:
    """The `paper-td3` preset (or `tiny`, whose 2 s evaluation horizon gets a steady window from 1 s): the preset these
    studies were run with, before the sample-efficiency defaults (README)."""
    cfg = preset_config("tiny" if tiny else "paper-td3")
    if tiny:
        cfg = cfg.replace(env=cfg.env.replace(sim=cfg.env.sim.replace(steady_t0=0.5 * cfg.eval_horizon)))
    return cfg


def with_controller(cfg: TrainConfig, kind: str) -> TrainConfig:
    """The same training config with another law under the compensator (`none`: TD3 alone)."""
    sim = cfg.env.sim
    return cfg.replace(env=cfg.env.replace(sim=sim.replace(controller=sim.controller.replace(controller=kind))))


def open_settings(cfg: TrainConfig) -> dict:
    """Every setting the paper leaves open, read from the config."""
    env, sim, td3 = cfg.env, cfg.env.sim, cfg.td3
    plant, dist, ctl = sim.plant, sim.disturbance, sim.controller
    return {
        "model_error": {"eps_mass": plant.eps_mass, "eps_damp": plant.eps_damp, "error_mode": plant.error_mode,
                        "meaning": "true coefficient = nominal x (1 + delta), delta ~ U(-eps, eps) per coefficient "
                                   "and rollout (damping eps for linear and quadratic terms)"},
        "disturbance": {"components": dist.disturbance, "paper_gain": dist.paper_gain,
                        "extra random perturbation": "none" if dist.components == ("paper",) else dist.disturbance},
        "dt": sim.dt, "rk4_substeps": sim.substeps,
        "episode_length_s": sim.horizon, "episode_steps": env.episode_steps, "episodes": cfg.episodes,
        "episode_start": sim.start, "random_phase": env.random_phase, "offset_std": list(env.offset_std),
        "eval_horizon_s": cfg.eval_horizon, "steady_window_s": [sim.steady_t0, cfg.eval_horizon],
        "eval_start": f"{sim.start} at mission time 0 (no start offset)",
        "reference": sim.reference.reference, "gains": {"k1": list(ctl.k1), "k2": list(ctl.k2), "kv": list(ctl.kv)},
        "actor_hidden": list(td3.actor_hidden), "critic_hidden": list(td3.critic_hidden),
        "gamma": td3.gamma, "actor_lr": td3.actor_lr, "critic_lr": td3.critic_lr, "batch_size": td3.batch_size,
        "policy_delay": td3.policy_delay, "xi": td3.xi, "policy_noise": td3.policy_noise,
        "noise_clip": td3.noise_clip, "expl_noise": td3.expl_noise,
        "vector_steps": cfg.total_steps, "transitions": cfg.total_steps * cfg.num_envs,
        "warmup_steps": cfg.warmup_steps, "updates_per_step": cfg.updates_per_step,
        "updates": (cfg.total_steps - cfg.warmup_steps) * cfg.updates_per_step,
        "num_envs": cfg.num_envs, "buffer_size": cfg.buffer_size,
        "observation": env.observation, "obs_dim": obs_dim(env), "action_scale": list(env.action_scale),
        "q_weight": list(env.q_weight), "r_weight": list(env.r_weight), "diverge_penalty": env.diverge_penalty,
        "tau_max": [v if math.isfinite(v) else "inf" for v in plant.tau_max], "thrust_lag": plant.thrust_lag,
        "divergence": {"nu_max": sim.nu_max, "r_max": sim.r_max, "err_max": sim.err_max},
        "heading_lost": {"heading_slip_max": sim.heading_slip_max, "heading_rms_max": sim.heading_rms_max},
        "hf_cutoff": sim.hf_cutoff,
        "smoothing": {"caps_temporal": td3.caps_temporal, "caps_spatial": td3.caps_spatial,
                      "caps_sigma": td3.caps_sigma, "rate_weight": env.rate_weight, "comp_lowpass": sim.comp_lowpass},
    }


def evaluate_seeds(cfg: TrainConfig, actor: list, seeds: list[int], num_rollouts: int,
                   devices: int = 1) -> list[dict]:
    """Per seed, (per_rollout, diverged) of L and LRL on the seed's test stream (each program compiled once; the
    policy parameters are an argument of the LRL program), the rollouts split over up to `devices` devices."""
    sim = eval_sim(cfg.env, cfg.eval_horizon)
    mesh = sharding.rollout_mesh(num_rollouts, devices)
    run_l = jax.jit(make_rollout(sim, num_rollouts, mesh=mesh))
    run_lrl = jax.jit(learned_rollout(cfg.env, cfg.td3, sim, num_rollouts, mesh=mesh))
    out = []
    for params, seed in zip(actor, seeds):
        key = stream_key(seed, "test")
        out.append({"L": jax.device_get(run_l(key)[:2]), "LRL": jax.device_get(run_lrl(key, params)[:2])})
    return out


def retune(cfg: TrainConfig, num_rollouts: int, seed: int, devices: int = 1) -> dict:
    """Grid search over uniform (k1, kv) for the nominal law on the seed's VALIDATION stream; fewest diverged plus
    heading-lost rollouts first, then the lowest sum over axes of the median steady MSE (the rollouts of every
    cell split over up to `devices` devices).

    Returns the grid results and the chosen gains.
    """
    sim = eval_sim(cfg.env, cfg.eval_horizon)
    pairs = list(itertools.product(GAIN_GRID, GAIN_GRID))
    cells = {"k1": jnp.asarray([[k1] * 3 for k1, _ in pairs], jnp.float32),
             "kv": jnp.asarray([[kv] * 3 for _, kv in pairs], jnp.float32)}

    def sim_of(cell):
        return sim.replace(controller=sim.controller.replace(k1=cell["k1"], kv=cell["kv"]))

    key = stream_key(seed, "validation")
    grid_run = grid_rollouts(sim_of, num_rollouts, mesh=sharding.rollout_mesh(num_rollouts, devices))
    runs = split_cells(*grid_run(cells, stack_keys([key] * len(pairs))))
    grid = []
    for (k1, kv), run in zip(pairs, runs):
        s = summarize(*run)
        med = s["mse_steady_median"]
        score = sum(med[a] for a in AXES) if med["x"] is not None else None
        grid.append({"k1": k1, "kv": kv, "steady_median_sum": score, "outcomes": s["outcomes"],
                     "mse_steady_median": med})
    ok = [g for g in grid if g["steady_median_sum"] is not None]
    lost = lambda g: g["outcomes"]["diverged"] + g["outcomes"]["heading_lost"]
    best = min(ok, key=lambda g: (lost(g), g["steady_median_sum"]))
    return {"grid": grid, "chosen": {"k1": best["k1"], "kv": best["kv"]},
            "tune_key": f"stream_key({seed}, 'validation')", "tune_rollouts": num_rollouts,
            "criterion": "fewest diverged plus heading-lost rollouts, then the lowest sum over axes of the median "
                         "steady MSE"}


def fixed_law_runs(cfg: TrainConfig, seeds: list[int], num_rollouts: int, gains: dict, devices: int = 1) -> dict:
    """Per seed, (per_rollout, diverged) of the oracle and the retuned L on the seed's test stream (one program
    each, the rollouts split over up to `devices` devices)."""
    mesh = sharding.rollout_mesh(num_rollouts, devices)
    sim = eval_sim(cfg.env, cfg.eval_horizon)
    keys = stack_keys([stream_key(s, "test") for s in seeds])
    tuned_sim = sim.replace(controller=sim.controller.replace(k1=(gains["k1"],) * 3, kv=(gains["kv"],) * 3))
    return {name: split_cells(*grid_rollouts(lambda _, s=s: s, num_rollouts, mesh=mesh)(jnp.zeros(len(seeds)), keys))
            for name, s in (("oracle", oracle_sim(sim)), ("retuned", tuned_sim))}


def td3_alone(cfg: TrainConfig, num_rollouts: int, seed: int) -> dict:
    """Train TD3 with no nominal law (controller none), same budget, one seed, and evaluate it on its test stream."""
    cfg_none = with_controller(cfg, "none")
    t = time.perf_counter()
    state, metrics = jax.jit(make_trainer(cfg_none).train)(stream_key(seed, "train"), cfg_none)
    metrics = jax.device_get(metrics)
    train_s = time.perf_counter() - t
    res = compare(cfg_none.env, cfg_none.td3, state.agent.actor_params, stream_key(seed, "test"), num_rollouts,
                  cfg.eval_horizon)
    div = res["LRL"]["diverged"]
    finite_losses = bool(np.all(np.isfinite(np.asarray(metrics["critic_loss"]))))
    status = (f"all {div} test rollouts diverged" if div == num_rollouts else
              f"{div} of {num_rollouts} test rollouts diverged" if div else "no test rollout diverged")
    sway = None
    ref, plant = cfg.env.sim.reference, cfg.env.sim.plant
    if ref.reference == "circle":  # psi_d = omega t: the circle is flown sideways at U = R omega
        speed = ref.radius * ref.omega
        sway = (plant.damp_lin[1] + plant.damp_quad[1] * speed) * speed
    return {"summary": res["LRL"], "no_control": res["L"], "status": status, "finite_losses": finite_losses,
            "train_seconds": train_s, "sway_force_needed": sway,
            "training": {k: np.asarray(metrics[k])[None] for k in TRAIN_METRICS}, "seed": seed}


def plot_training(metrics: dict, cfg: TrainConfig, path: Path, alone: dict | None = None) -> None:
    """Per-chunk training metrics across seeds: mean line, min/max band (and TD3 alone dashed, if given)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = (("reward", "reward per step"), ("mse_x", "MSE x [m²]"), ("mse_y", "MSE y [m²]"),
             ("mse_psi", "MSE psi [rad²]"), ("critic_loss", "critic loss"), ("q_mean", "mean Q"))
    steps = (np.arange(cfg.num_chunks) + 1) * cfg.chunk_steps
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True)
    for ax, (k, label) in zip(axes.flat, names):
        v = np.asarray(metrics[k], np.float64)
        ax.plot(steps, v.mean(0), color="C1", label=f"LRL mean of {v.shape[0]} seeds")
        ax.fill_between(steps, v.min(0), v.max(0), color="C1", alpha=0.25, label="min/max over seeds")
        if alone is not None:
            ax.plot(steps, np.asarray(alone[k], np.float64)[0], "C2--", lw=1, label="TD3 alone (first seed)")
        if k.startswith("mse") or k == "critic_loss":
            ax.set_yscale("log")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("vector steps")
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle(f"training ({cfg.num_envs} envs; warmup {cfg.warmup_steps} steps; exploration noise on; "
                 "random start phase/offset)")
    fig.tight_layout()
    report.write_figure(path, fig, dpi=110)
    plt.close(fig)


def write_figures(cfg: TrainConfig, params0, seed: int, out: Path, metrics: dict, alone: dict | None) -> list[str]:
    """Fig. 3 and Fig. 4 analogues, forces (first seed, test rollout 0) and training curves."""
    from auvjax.plots import plot_errors, plot_forces, plot_trajectory

    tr = traces(cfg.env, cfg.td3, params0, stream_key(seed, "test"), cfg.eval_horizon)
    files = {"fig3_trajectory.png": lambda p: plot_trajectory(None, p, "Fig. 3 analogue: L (nominal) vs LRL "
                                                              f"(nominal + TD3), seed {seed}, test rollout 0",
                                                              others=tr),
             "fig4_errors.png": lambda p: plot_errors(tr, p, "Fig. 4 analogue: tracking errors e = eta - eta_d"),
             "forces.png": lambda p: plot_forces(tr["LRL"], p, cfg.env.sim.plant.tau_max,
                                                 "LRL forces (nominal, compensating, total)"),
             "training_curves.png": lambda p: plot_training(metrics, cfg, p, alone)}
    for name, draw in files.items():
        draw(out / name)
    return list(files)


def main_table(res: dict) -> list[str]:
    """The measured table: one row per controller, mean ± 95% CI across seeds."""
    return report.table(["controller", "MSE x", "MSE y", "MSE psi", "steady x", "steady y", "steady psi", "diverged"],
                        ([res["labels"][name], *(fmt(row[m][a], row[m + "_ci95"][a]) for m in METRICS for a in AXES),
                          f"{row['diverged']}/{row['num_rollouts']}"] for name, row in res["rows"].items()))


def _iqr(block: dict, name: str, a: str, digits: int = 2) -> str:
    med, q25, q75 = (block[f"{name}_{k}"][a] for k in ("median", "q25", "q75"))
    return "n/a" if med is None else f"{med:.{digits}e} [{q25:.1e}, {q75:.1e}]"


def outcome_table(res: dict) -> list[str]:
    """Outcome counts and the median MSE with quartiles of every row, pooled over seeds (all its rollouts)."""
    def row(name, r):
        pooled = r["pooled"]
        return [res["labels"][name], *(r["outcomes"][o] for o in OUTCOMES), *(_iqr(pooled, "mse", a) for a in AXES),
                " / ".join(fmt(pooled["tracked"]["mse"][a], digits=2) for a in AXES)]

    return report.table(["controller", "tracked", "heading_lost", "diverged", "median MSE x [q25, q75]", "y", "psi",
                         "mean MSE over tracked only x / y / psi"], (row(n, r) for n, r in res["rows"].items()))


def control_table(res: dict) -> list[str]:
    """Control quality of every row over its non-diverged rollouts, pooled over seeds."""
    return report.table(["row", "control rate x / y / psi [N/s, N/s, N m/s]", "power above the cutoff x / y / psi",
                         "peak abs(tau) x / y / psi", "compensator saturation x / y / psi"],
                        ([res["labels"][name], per_axis_text(p["control_rate"], ".4g"),
                          per_axis_text(p["hf_fraction"], ".3f"), per_axis_text(p["peak_tau"], ".4g"),
                          per_axis_text(p["saturation_fraction"], ".3f")]
                         for name, p in ((n, r["pooled"]) for n, r in res["rows"].items())))


def paired_table(block: dict, labels: dict) -> list[str]:
    """Per-rollout MSE ratios row / L on the kept scenarios: median [q25, q75], 1 - median, 1 - ratio of means."""
    lines = ["| row | ratio to L, x: median [q25, q75] | y | psi | reduction (1 - median ratio) x / y / psi | "
             "reduction of the means x / y / psi | steady: 1 - median ratio x / y / psi |",
             "|---|---|---|---|---|---|---|"]
    for name, vs in block["vs_L"].items():
        r = vs["ratio"]
        cells = [("n/a" if r["median"][a] is None else f"{r['median'][a]:.3g} [{r['q25'][a]:.2g}, {r['q75'][a]:.2g}]")
                 for a in AXES]
        lines.append(f"| {labels[name]} | " + " | ".join(cells) + " | "
                     + " / ".join(pct(vs["reduction_median"][a]) for a in AXES) + " | "
                     + " / ".join(pct(vs["reduction_of_means"][a]) for a in AXES) + " | "
                     + " / ".join(pct(vs["steady"]["reduction_median"][a]) for a in AXES) + " |")
    return lines


def reduction_table(res: dict) -> list[str]:
    """Reductions relative to L of every row, beside the paper's."""
    return report.table(["row", "x", "y", "psi", "steady x", "steady y", "steady psi"],
                        [["paper LRL (Table 1)", *(pct(PAPER_REDUCTION[a]) for a in AXES), "", "", ""]]
                        + [[res["labels"][name], *(pct(r[m][a]) for m in METRICS for a in AXES)]
                           for name, r in res["reduction_vs_L"].items()])


def td3_alone_verdict(res: dict) -> str:
    """Whether TD3 without the nominal law tracks, from its row against the first seed's L (same test rollouts)."""
    ta, row, base = res["td3_alone"], res["rows"]["td3_alone"], res["rows"]["L"]["per_seed"][0]
    if row["diverged"] == row["num_rollouts"]:
        text = f"FAILED: all {row['diverged']} test rollouts diverged"
    else:
        ratios = {a: row["mse"][a] / base["mse"][a] for a in AXES if row["mse"][a] is not None and base["mse"][a]}
        worse = any(r > 1 for r in ratios.values())
        text = ("FAILED to track" if worse else "tracks") + ": MSE " + ", ".join(
            f"{a} {r:.3g}x" for a, r in ratios.items()) + f" that of L (seed {res['seeds'][0]})"
        if row["diverged"]:
            text += f"; {row['diverged']}/{row['num_rollouts']} test rollouts diverged"
        else:
            text += "; no test rollout diverged"
    if not ta.get("finite_losses", True):
        text += "; training losses became non-finite"
    return text


def per_seed_table(res: dict) -> list[str]:
    """L and LRL of every seed, and the reduction on that seed's rollouts."""
    lines = ["| seed | L MSE x / y / psi | LRL MSE x / y / psi | reduction x / y / psi | steady reduction "
             "x / y / psi | paired: 1 - median ratio x / y / psi (n) | outcomes L | outcomes LRL |",
             "|---|---|---|---|---|---|---|---|"]
    L, LRL, ps = res["rows"]["L"]["per_seed"], res["rows"]["LRL"]["per_seed"], res["lrl_reduction_per_seed"]
    for i, seed in enumerate(res["seeds"]):
        def three(s):
            return " / ".join("n/a" if s["mse"][a] is None else f"{s['mse'][a]:.3g}" for a in AXES)

        def red(m):
            return " / ".join(pct(ps[m][a]["per_seed"][i]) for a in AXES)

        pair = res["paired_per_seed"][i]
        counts = lambda s: " / ".join(str(s["outcomes"][o]) for o in OUTCOMES)
        lines.append(f"| {seed} | {three(L[i])} | {three(LRL[i])} | {red('mse')} | {red('mse_steady')} | "
                     + " / ".join(pct(pair["reduction_median"][a]) for a in AXES) + f" ({pair['n']}) | "
                     f"{counts(L[i])} | {counts(LRL[i])} |")
    return lines


def _pm(d: dict) -> str:
    return pct(d["mean"]) + (f" ± {100 * d['ci95']:.1f}" if d["ci95"] is not None else "")


def markdown(res: dict) -> str:
    """The report."""
    st = res["settings"]
    n_seeds, n_roll = len(res["seeds"]), res["eval_rollouts"]
    lines = report.header(
        f"Table 1 reproduction ({res['preset']} preset)", res["command"],
        f"Wall time: {res['wall_s']['total']:.0f} s in all (training {res['wall_s']['train']:.0f} s for {n_seeds} "
        "seeds in one vmapped program"
        + (f", TD3 alone {res['wall_s']['td3_alone']:.0f} s" if "td3_alone" in res["wall_s"] else "")
        + f", evaluation and figures {res['wall_s']['eval']:.0f} s), JAX backend `{res['backend']}`.",
        prov=res.get(report.KEY))
    lines += [f"Seeds {', '.join(map(str, res['seeds']))}: fresh, never used while the preset was developed; each "
             f"trained on its train stream and evaluated on its TEST stream (`streams.stream_key(seed, 'test')`, "
             f"{n_roll} rollouts per seed, the same scenarios for every row). Nothing here was chosen on these "
             f"numbers: the retuned gains come from the validation stream. Whole horizon: 0-{st['eval_horizon_s']:g} "
             f"s; steady state: {st['steady_window_s'][0]:g}-{st['steady_window_s'][1]:g} s. x, y in m², psi in "
             "rad².", "",
             "Outcome of every rollout (`auvjax/outcomes.py`): **diverged** (non-finite, |u| or |v| > "
             f"{st['divergence']['nu_max']:g} m/s, |r| > {st['divergence']['r_max']:g} rad/s or position error > "
             f"{st['divergence']['err_max']:g} m), **heading_lost** (heading slipped past "
             f"{st['heading_lost']['heading_slip_max']:.3g} rad, or steady RMS heading error > "
             f"{st['heading_lost']['heading_rms_max']:g} rad), else **tracked**.", "",
             "## Headline: paired, on the same scenarios", "",
             f"A scenario that diverged under any of L, LRL, oracle and retuned L is left out for all of them: "
             f"**{res['paired']['n']}** of {n_seeds * n_roll} scenarios kept ({res['paired']['excluded']} left out). "
             "Per-rollout MSE ratio to L over the kept scenarios, pooled over seeds:", ""]
    lines += paired_table(res["paired"], res["labels"])
    lines += ["", "Outcomes and robust statistics over all rollouts of every seed (diverged ones excluded from "
              "the medians):", ""]
    lines += outcome_table(res)
    lines += ["", f"Control quality (mean over the non-diverged rollouts of all seeds; power above "
              f"{st['hf_cutoff']:g} rad/s against the variance of tau; saturation: share of samples with the "
              "compensator's |a| > 0.99):", ""]
    lines += control_table(res)
    hs = res["heading_stable"]
    lines += ["", "## The heading-stable regime", "",
              f"The same paired comparison restricted to the scenarios in which L keeps its heading (outcome tracked "
              f"under L): **{hs['n']}** scenarios. Here the compensator cannot gain by stabilising the heading loop; "
              "what it does for x and y is extra tracking.", ""]
    lines += paired_table(hs, res["labels"])
    lines += ["", "## Means (unpaired, the paper's statistic)", "",
              "MSE per axis over each row's own non-diverged rollouts per seed, then mean ± 95% CI (exact Student t) "
              "across the per-seed means; the diverged column counts rollouts over all seeds.", ""]
    lines += main_table(res)
    lines += ["", "Paper, Table 1 (its MSE definition, horizon and model error are not stated):", "",
              "| controller | MSE x | MSE y | MSE psi |", "|---|---|---|---|"]
    for name in ("L", "LRL"):
        lines.append(f"| {name} (paper) | " + " | ".join(f"{PAPER_TABLE1[name][a]:.4f}" for a in AXES) + " |")
    lines += ["", "## Reductions of MSE relative to L (1 - row / L, from the across-seed means)", ""]
    lines += reduction_table(res)
    ps = res["lrl_reduction_per_seed"]
    lines += ["", "LRL reduction computed per seed (1 - LRL/L on that seed's rollouts), mean ± 95% CI across seeds: "
              "whole horizon " + ", ".join(f"{a} {_pm(ps['mse'][a])}" for a in AXES) + "; steady state "
              + ", ".join(f"{a} {_pm(ps['mse_steady'][a])}" for a in AXES) + " (percentage points).", ""]
    lines += ["Per seed (its test stream; a seed's MSE is over its non-diverged rollouts; paired: L and LRL on the "
              "scenarios where neither diverged; outcomes tracked / heading_lost / diverged):", ""]
    lines += per_seed_table(res)
    defined = {m: {a: [v for v in ps[m][a]["per_seed"] if v is not None] for a in AXES} for m in ps}
    med = {m: {a: float(np.median(defined[m][a])) if defined[m][a] else None for a in AXES} for m in ps}
    bad = [seed for i, seed in enumerate(res["seeds"])
           if any((ps[m][a]["per_seed"][i] or 0.0) < 0 for m in ps for a in AXES)
           or res["rows"]["LRL"]["per_seed"][i]["diverged"] > res["rows"]["L"]["per_seed"][i]["diverged"]]
    lines += ["", "Median per-seed reduction: whole horizon " + ", ".join(f"{a} {pct(med['mse'][a])}" for a in AXES)
              + "; steady state " + ", ".join(f"{a} {pct(med['mse_steady'][a])}" for a in AXES) + ".  ",
              ("Seeds where LRL is worse than L (a negative reduction or more diverged rollouts): "
               + ", ".join(str(b) for b in bad) + " of " + str(n_seeds) + "; see `training_curves.png` (the "
               "min/max band) for how their training went.") if bad else
              "LRL beats L on every seed and axis.", ""]
    beats = res["beats_paper"]
    lines.append("Beats the paper's reductions (55 / 71 / 67 %) with the across-seed means? whole horizon: "
                 + ", ".join(f"{a} {'yes' if beats['mse'][a] else 'no'}" for a in AXES) + "; steady state: "
                 + ", ".join(f"{a} {'yes' if beats['mse_steady'][a] else 'no'}" for a in AXES) + "; with the "
                 "per-seed medians? " + ", ".join(f"{a} {'yes' if (med['mse'][a] or -1) > PAPER_REDUCTION[a] else 'no'}"
                                                  for a in AXES) + " (whole).")
    rt = res["retune"]
    lines += ["", "## Baselines", "",
              "- **oracle**: the same backstepping law with the true plant of each rollout and the true disturbance "
              "fed forward (`controller=oracle`): the floor for any compensator.",
              f"- **L retuned**: the nominal law with uniform gains chosen from k1 x kv in {list(GAIN_GRID)}² on "
              f"{rt['tune_rollouts']} rollouts of the validation stream `{rt['tune_key']}` ({rt['criterion']}); "
              f"chosen **k1 = {rt['chosen']['k1']:g}, kv = {rt['chosen']['kv']:g}** (k2 unchanged), then "
              "evaluated on the test streams like every other row. Grid (sum of median steady MSE; diverged + "
              "heading-lost):",
              "", "| k1 \\ kv | " + " | ".join(f"{v:g}" for v in GAIN_GRID) + " |",
              "|---|" + "---|" * len(GAIN_GRID)]
    for k1 in GAIN_GRID:
        cells = []
        for kv in GAIN_GRID:
            g = next(g for g in rt["grid"] if g["k1"] == k1 and g["kv"] == kv)
            lost = g["outcomes"]["diverged"] + g["outcomes"]["heading_lost"]
            cells.append(("n/a" if g["steady_median_sum"] is None else f"{g['steady_median_sum']:.3g}")
                         + (f" ({lost} lost)" if lost else ""))
        lines.append(f"| {k1:g} | " + " | ".join(cells) + " |")
    if res.get("td3_alone"):
        ta = res["td3_alone"]
        lines += ["", f"- **TD3 alone**: `controller=none` under the same compensator, observation, action scale "
                  f"and training budget, seed {ta['seed']} only. Result: **{td3_alone_verdict(res)}**. Without any "
                  f"control "
                  f"(tau = 0) {ta['no_control']['diverged']}/{ta['no_control']['num_rollouts']} rollouts diverge. "
                  f"The action scale caps the compensator at ±({', '.join(f'{v:g}' for v in st['action_scale'])}) "
                  "N, N, N m" + (f"; holding the paper's circle with psi_d = omega t needs a steady sway force of "
                                 f"about {ta['sway_force_needed']:.0f} N" if ta.get("sway_force_needed") else "")
                  + "."]
    lines += ["", "## Settings the paper leaves open (read from the config)", "", "| setting | value |", "|---|---|"]
    for k, v in st.items():
        if k == "tau_max":  # infinite limits are None in the JSON
            v = ["inf" if x is None else x for x in v]
        for kk, vv in (v.items() if isinstance(v, dict) else [(None, v)]):
            lines.append(f"| {k}{'.' + kk if kk else ''} | {vv} |")
    lines += ["", f"The full configuration is in `paper_table1.json` (`config`); seed {res['seeds'][0]}'s trained "
              f"state (no replay buffer) is in `{res['checkpoint']}/` (`auvjax.checkpoint.load_policy`).", "",
              "## Figures", ""] + [f"- `{f}`" for f in res["figures"]]
    lines += ["", "Notes: the training curves are measured on the training episodes (random start phase and offset, "
              "exploration noise, the first chunk includes the warm-up with the nominal law plus noise), so their "
              "MSE is not the test MSE of the table. The paper's absolute MSEs are not reachable with its stated "
              "gains and disturbance (see /work/shared/paper/NOTES.md); the comparison is by reduction."]
    return report.document(lines)


def main(argv=None) -> int:
    """Train, evaluate, write the table, figures and checkpoint; print the table and the wall time."""
    args = parse(sys.argv[1:] if argv is None else argv)
    t_all = time.perf_counter()
    if args.render_only:
        out = cli.output_dir(PROG, "--out", args.out)
        try:
            res = files.read_json(out / "paper_table1.json")
        except files.FileFormatError as err:
            cli.fail(PROG, f"argument --render-only: {err}")
        with cli.writing(PROG, "--out", out):
            files.write_text(out / "paper_table1.md", markdown(res))
        print("\n".join(main_table(res)))
        print(f"rewrote {out}/paper_table1.md from {out}/paper_table1.json")
        return 0
    cli.use_compile_cache(args.compile_cache, PROG)
    devices = cli.split_devices(PROG, args.devices, {"--eval-rollouts": args.eval_rollouts,
                                                     "--tune-rollouts": args.tune_rollouts}, adapt=False)
    out = cli.output_dir(PROG, "--out", args.out)
    cfg = experiment_config(args.tiny)
    seeds = args.seeds
    print(f"training seeds {seeds} x {cfg.total_steps} vector steps x {cfg.num_envs} envs in one program "
          f"({jax.default_backend()}, {devices} device(s))", file=sys.stderr, flush=True)
    t = time.perf_counter()
    state, metrics = train_seeds(cfg, seeds, devices)
    metrics = {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
    train_s = time.perf_counter() - t
    print(f"trained in {train_s:.1f} s", file=sys.stderr, flush=True)
    ckpt = f"paper_seed{seeds[0]}"
    with cli.writing(PROG, "--out", out):
        checkpoint.save(out / ckpt, jax.tree.map(lambda x: x[0], state), cfg, include_buffer=False, seed=seeds[0])
    actor = [jax.tree.map(lambda x, i=i: x[i], state.agent.actor_params) for i in range(len(seeds))]
    del state

    t = time.perf_counter()
    runs = evaluate_seeds(cfg, actor, seeds, args.eval_rollouts, devices)
    print(f"evaluated L and LRL ({time.perf_counter() - t:.1f} s)", file=sys.stderr, flush=True)
    rt = retune(cfg, args.tune_rollouts, seeds[0], devices)
    fixed = fixed_law_runs(cfg, seeds, args.eval_rollouts, rt["chosen"], devices)
    for name, per_seed_runs in fixed.items():
        for r, run in zip(runs, per_seed_runs):
            r[name] = run
    eval_s = time.perf_counter() - t

    rows = {}
    for name in PAIRED:
        row = across_seeds([summarize(*r[name]) for r in runs])
        row["pooled"] = summarize(*pool([r[name] for r in runs]))
        row["outcomes"] = row["pooled"]["outcomes"]
        rows[name] = row
    labels = {"L": "L (nominal backstepping)", "LRL": "LRL (L + TD3)", "oracle": "oracle (true model + d fed forward)",
              "retuned": f"L retuned (k1={rt['chosen']['k1']:g}, kv={rt['chosen']['kv']:g})",
              "td3_alone": f"TD3 alone (no nominal law, seed {seeds[0]})"}
    pooled = {name: pool([r[name] for r in runs]) for name in PAIRED}
    pair = paired(pooled, base="L")
    heading_stable = paired(pooled, base="L", subset=pooled["L"][0]["outcome"] == TRACKED)
    paired_block = lambda p: {"n": p["n"], "excluded": p["excluded"], "reduction_median": p["vs_base"]["LRL"][
        "reduction_median"], "vs_L": p["vs_base"], "summaries": p["summaries"]}
    pair_per_seed = []
    for r in runs:
        p = paired({"L": r["L"], "LRL": r["LRL"]}, base="L")
        pair_per_seed.append({"n": p["n"], "excluded": p["excluded"], **p["vs_base"]["LRL"]})
    wall = {"train": train_s}
    alone = None
    if not args.no_td3_alone:
        print(f"training TD3 alone (controller none, seed {seeds[0]})", file=sys.stderr, flush=True)
        alone = td3_alone(cfg, args.eval_rollouts, seeds[0])
        rows["td3_alone"] = across_seeds([alone["summary"]])
        rows["td3_alone"]["pooled"] = alone["summary"]
        rows["td3_alone"]["outcomes"] = alone["summary"]["outcomes"]
    t = time.perf_counter()
    with cli.writing(PROG, "--out", out):
        figures = write_figures(cfg, actor[0], seeds[0], out, metrics, alone["training"] if alone else None)
    eval_s += time.perf_counter() - t
    wall["eval"] = eval_s
    wall["total"] = time.perf_counter() - t_all

    red = {name: reduction(rows["L"], row) for name, row in rows.items() if name != "L"}
    lrl_ps = {}
    for m in ("mse", "mse_steady"):
        lrl_ps[m] = {}
        for a in AXES:
            vals = [reduction(rows["L"]["per_seed"][i], rows["LRL"]["per_seed"][i])[m][a] for i in range(len(seeds))]
            mean, ci = mean_ci(np.asarray([v for v in vals if v is not None]))
            lrl_ps[m][a] = {"mean": mean, "ci95": ci, "per_seed": vals}  # None where undefined, seeds line up
    beats = {m: {a: red["LRL"][m][a] is not None and red["LRL"][m][a] > PAPER_REDUCTION[a] for a in AXES}
             for m in ("mse", "mse_steady")}
    res = {"preset": "tiny" if args.tiny else "paper-td3", "command": command_line(), "backend": jax.default_backend(),
           "seeds": seeds, "streams": {"train": "train", "select": "validation", "report": "test"},
           "eval_rollouts": args.eval_rollouts, "settings": open_settings(cfg),
           "config": config.config_to_dict(cfg), "rows": rows, "labels": labels,
           "outcomes": {name: row["outcomes"] for name, row in rows.items()},
           "paired": paired_block(pair), "heading_stable": paired_block(heading_stable),
           "paired_per_seed": pair_per_seed, "reduction_vs_L": red,
           "lrl_reduction_per_seed": lrl_ps, "beats_paper": beats,
           "paper": {"table1": PAPER_TABLE1, "reduction": PAPER_REDUCTION}, "retune": rt,
           "td3_alone": None if alone is None else {k: v for k, v in alone.items() if k != "training"},
           "training": {"chunk_vector_steps": ((np.arange(cfg.num_chunks) + 1) * cfg.chunk_steps).tolist(),
                        "per_seed": {k: metrics[k] for k in TRAIN_METRICS},
                        "td3_alone": None if alone is None else alone["training"]},
           "figures": figures, "checkpoint": ckpt, "wall_s": wall, "devices": devices}
    with cli.writing(PROG, "--out", out):
        report.write(out / "paper_table1.json", res, markdown, compact=True)
    print("\n".join(paired_table(res["paired"], labels)))
    print("\n".join(outcome_table(res)))
    print(f"paired over {pair['n']} scenarios; heading-stable regime (L tracked): {heading_stable['n']}")
    print(f"wall time {wall['total']:.1f} s (training {train_s:.1f} s); wrote {out}/paper_table1.md, .json, "
          f"{len(figures)} figures and {out}/{ckpt}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
