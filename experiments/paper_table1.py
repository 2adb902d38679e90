"""Reproduce the paper's Table 1 (per-axis tracking MSE of L and LRL) across seeds, with stronger baselines.

    python experiments/paper_table1.py [--seeds 5] [--eval-rollouts 256] [--tiny] [--out experiments/results]

Trains the `paper` preset for S seeds in ONE program (`jit(vmap(trainer.train))`), evaluates every seed on
held-out rollouts (`evaluation.compare` with `eval_key(seed)`, see `compare_seeds`), and writes `paper_table1.md`/`.json` and
figures into --out. Rows: L (nominal backstepping), LRL (L + TD3), oracle (true model and disturbance fed
forward), L with (k1, kv) retuned by a grid search on a separate key, and TD3 alone (no nominal law, same
budget, one seed). Seed 0's train state (no buffer) is saved to --out/paper_seed0/ for robustness.py.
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

from common import (PAPER_REDUCTION, PAPER_TABLE1, across_seeds, command_line, fmt, grid_rollouts,  # noqa: E402
                    pct, stack_keys, summarize_cells, write_json)

from auvjax import checkpoint  # noqa: E402
from auvjax.env import obs_dim  # noqa: E402
from auvjax.evaluation import compare, compensator, eval_key, eval_sim, reduction, traces  # noqa: E402
from auvjax.metrics import AXES, mean_ci, summarize  # noqa: E402
from auvjax.rollout import make_rollout  # noqa: E402
from auvjax.train import preset_config  # noqa: E402
from auvjax.trainer import TrainConfig, make_trainer  # noqa: E402

GAIN_GRID = (0.5, 1.0, 2.0, 4.0, 8.0)  # k1 and kv candidates (the same value on all three axes)
TUNE_KEY = 0x7E_7E_7E  # jax.random.key(TUNE_KEY): the retuning scenarios, disjoint from every eval_key(seed)
TRAIN_METRICS = ("reward", "mse_x", "mse_y", "mse_psi", "critic_loss", "q_mean", "actor_loss", "return",
                 "diverged", "updates")


def parse(argv) -> argparse.Namespace:
    """Command-line options."""
    p = argparse.ArgumentParser(prog="python experiments/paper_table1.py", description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=None, help="seeds 0..S-1 trained in one program [5; --tiny: 2]")
    p.add_argument("--eval-rollouts", type=int, default=None,
                   help="held-out rollouts per seed and controller [256; --tiny: 4]")
    p.add_argument("--tune-rollouts", type=int, default=None,
                   help="rollouts per gain pair in the retuning search [128; --tiny: 4]")
    p.add_argument("--tiny", action="store_true", help="smoke-test size: the `tiny` preset, short horizons")
    p.add_argument("--out", default="experiments/results", help="output folder [experiments/results]")
    p.add_argument("--no-td3-alone", action="store_true", help="skip the TD3-alone (controller none) row")
    p.add_argument("--render-only", action="store_true",
                   help="only rewrite paper_table1.md (and print the table) from the paper_table1.json in --out")
    args = p.parse_args(argv)
    args.seeds = args.seeds or (2 if args.tiny else 5)
    args.eval_rollouts = args.eval_rollouts or (4 if args.tiny else 256)
    args.tune_rollouts = args.tune_rollouts or (4 if args.tiny else 128)
    for name in ("seeds", "eval_rollouts", "tune_rollouts"):
        if getattr(args, name) < 1:
            p.error(f"argument --{name.replace('_', '-')}: must be >= 1")
    return args


def experiment_config(tiny: bool) -> TrainConfig:
    """The `paper` preset (or `tiny`, whose 2 s evaluation horizon gets a steady window from 1 s)."""
    cfg = preset_config("tiny" if tiny else "paper")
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
        "divergence": {"nu_max": sim.nu_max, "err_max": sim.err_max},
    }


def compare_seeds(cfg: TrainConfig, actor: list, seeds: list[int], num_rollouts: int) -> list[dict]:
    """`evaluation.compare(cfg.env, cfg.td3, actor[i], eval_key(seed_i), ...)` for every seed.

    The same make_rollout programs and keys as compare, but each compiled once and called per seed (the
    policy parameters are an argument of the LRL program), instead of twice per seed.
    """
    sim = eval_sim(cfg.env, cfg.eval_horizon)
    run_l = make_rollout(sim, num_rollouts)
    run_lrl = make_rollout(sim, num_rollouts, compensator=compensator(cfg.env, cfg.td3))
    out = []
    for params, seed in zip(actor, seeds):
        key = eval_key(seed)
        base = summarize(*jax.device_get(run_l(key)[:2]))
        learned = summarize(*jax.device_get(run_lrl(key, params)[:2]))
        out.append({"L": base, "LRL": learned, "reduction": reduction(base, learned)})
    return out


def retune(cfg: TrainConfig, num_rollouts: int) -> dict:
    """Grid search over uniform (k1, kv) for the nominal law on the tuning key; the lowest steady MSE sum wins.

    Candidates with fewer diverged rollouts win first. Returns the grid results and the chosen gains.
    """
    sim = eval_sim(cfg.env, cfg.eval_horizon)
    pairs = list(itertools.product(GAIN_GRID, GAIN_GRID))
    cells = {"k1": jnp.asarray([[k1] * 3 for k1, _ in pairs], jnp.float32),
             "kv": jnp.asarray([[kv] * 3 for _, kv in pairs], jnp.float32)}

    def sim_of(cell):
        return sim.replace(controller=sim.controller.replace(k1=cell["k1"], kv=cell["kv"]))

    key = jax.random.key(TUNE_KEY)
    summaries = summarize_cells(*grid_rollouts(sim_of, num_rollouts)(cells, stack_keys([key] * len(pairs))))
    grid = []
    for (k1, kv), s in zip(pairs, summaries):
        score = sum(s["mse_steady"][a] for a in AXES) if s["mse_steady"]["x"] is not None else None
        grid.append({"k1": k1, "kv": kv, "steady_mse_sum": score, "diverged": s["diverged"],
                     "mse_steady": s["mse_steady"]})
    ok = [g for g in grid if g["steady_mse_sum"] is not None]
    best = min(ok, key=lambda g: (g["diverged"], g["steady_mse_sum"]))
    return {"grid": grid, "chosen": {"k1": best["k1"], "kv": best["kv"]}, "tune_key": f"jax.random.key({TUNE_KEY})",
            "tune_rollouts": num_rollouts, "criterion": "fewest diverged, then lowest sum over axes of steady MSE"}


def fixed_law_rows(cfg: TrainConfig, seeds: list[int], num_rollouts: int, gains: dict) -> dict:
    """Oracle and retuned-L per-seed summaries on each seed's held-out key (one program each)."""
    sim = eval_sim(cfg.env, cfg.eval_horizon)
    keys = stack_keys([eval_key(s) for s in seeds])
    oracle_sim = sim.replace(controller=sim.controller.replace(controller="oracle"))
    oracle = summarize_cells(*grid_rollouts(lambda _: oracle_sim, num_rollouts)(jnp.zeros(len(seeds)), keys))
    tuned_sim = sim.replace(controller=sim.controller.replace(k1=(gains["k1"],) * 3, kv=(gains["kv"],) * 3))
    tuned = summarize_cells(*grid_rollouts(lambda _: tuned_sim, num_rollouts)(jnp.zeros(len(seeds)), keys))
    return {"oracle": oracle, "retuned": tuned}


def td3_alone(cfg: TrainConfig, num_rollouts: int) -> dict:
    """Train TD3 with no nominal law (controller none), same budget, seed 0, and evaluate it held out."""
    cfg_none = with_controller(cfg, "none")
    t = time.perf_counter()
    state, metrics = jax.jit(make_trainer(cfg_none).train)(jax.random.key(0), cfg_none)
    metrics = jax.device_get(metrics)
    train_s = time.perf_counter() - t
    res = compare(cfg_none.env, cfg_none.td3, state.agent.actor_params, eval_key(0), num_rollouts, cfg.eval_horizon)
    div = res["LRL"]["diverged"]
    finite_losses = bool(np.all(np.isfinite(np.asarray(metrics["critic_loss"]))))
    status = (f"all {div} held-out rollouts diverged" if div == num_rollouts else
              f"{div} of {num_rollouts} held-out rollouts diverged" if div else "no held-out rollout diverged")
    sway = None
    ref, plant = cfg.env.sim.reference, cfg.env.sim.plant
    if ref.reference == "circle":  # psi_d = omega t: the circle is flown sideways at U = R omega
        speed = ref.radius * ref.omega
        sway = (plant.damp_lin[1] + plant.damp_quad[1] * speed) * speed
    return {"summary": res["LRL"], "no_control": res["L"], "status": status, "finite_losses": finite_losses,
            "train_seconds": train_s, "sway_force_needed": sway,
            "training": {k: np.asarray(metrics[k])[None] for k in TRAIN_METRICS}, "seed": 0}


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
            ax.plot(steps, np.asarray(alone[k], np.float64)[0], "C2--", lw=1, label="TD3 alone (seed 0)")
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
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_figures(cfg: TrainConfig, params0, out: Path, metrics: dict, alone: dict | None) -> list[str]:
    """Fig. 3 and Fig. 4 analogues, forces (seed 0, held-out rollout 0) and training curves."""
    from auvjax.plots import plot_errors, plot_forces, plot_trajectory

    tr = traces(cfg.env, cfg.td3, params0, eval_key(0), cfg.eval_horizon)
    files = {"fig3_trajectory.png": lambda p: plot_trajectory(None, p, "Fig. 3 analogue: L (nominal) vs LRL "
                                                              "(nominal + TD3), seed 0, held-out rollout 0", others=tr),
             "fig4_errors.png": lambda p: plot_errors(tr, p, "Fig. 4 analogue: tracking errors e = eta - eta_d"),
             "forces.png": lambda p: plot_forces(tr["LRL"], p, cfg.env.sim.plant.tau_max,
                                                 "LRL forces (nominal, compensating, total)"),
             "training_curves.png": lambda p: plot_training(metrics, cfg, p, alone)}
    for name, draw in files.items():
        draw(out / name)
    return list(files)


def main_table(res: dict) -> list[str]:
    """The measured table: one row per controller, mean ± 95% CI across seeds."""
    lines = ["| controller | MSE x | MSE y | MSE psi | steady x | steady y | steady psi | diverged |",
             "|---|---|---|---|---|---|---|---|"]
    for name, row in res["rows"].items():
        cells = [fmt(row[m][a], row[m + "_ci95"][a]) for m in ("mse", "mse_steady") for a in AXES]
        lines.append(f"| {res['labels'][name]} | " + " | ".join(cells)
                     + f" | {row['diverged']}/{row['num_rollouts']} |")
    return lines


def reduction_table(res: dict) -> list[str]:
    """Reductions relative to L of every row, beside the paper's."""
    lines = ["| row | x | y | psi | steady x | steady y | steady psi |", "|---|---|---|---|---|---|---|",
             "| paper LRL (Table 1) | " + " | ".join(pct(PAPER_REDUCTION[a]) for a in AXES) + " | | | |"]
    for name, r in res["reduction_vs_L"].items():
        lines.append(f"| {res['labels'][name]} | " + " | ".join(pct(r[m][a]) for m in ("mse", "mse_steady")
                                                                for a in AXES) + " |")
    return lines


def td3_alone_verdict(res: dict) -> str:
    """Whether TD3 without the nominal law tracks, from its row against seed 0's L (same held-out rollouts)."""
    ta, row, base = res["td3_alone"], res["rows"]["td3_alone"], res["rows"]["L"]["per_seed"][0]
    if row["diverged"] == row["num_rollouts"]:
        text = f"FAILED: all {row['diverged']} held-out rollouts diverged"
    else:
        ratios = {a: row["mse"][a] / base["mse"][a] for a in AXES if row["mse"][a] is not None and base["mse"][a]}
        worse = any(r > 1 for r in ratios.values())
        text = ("FAILED to track" if worse else "tracks") + ": MSE " + ", ".join(
            f"{a} {r:.3g}x" for a, r in ratios.items()) + " that of L (seed 0)"
        if row["diverged"]:
            text += f"; {row['diverged']}/{row['num_rollouts']} held-out rollouts diverged"
        else:
            text += "; no held-out rollout diverged"
    if not ta.get("finite_losses", True):
        text += "; training losses became non-finite"
    return text


def per_seed_table(res: dict) -> list[str]:
    """L and LRL of every seed, and the reduction on that seed's rollouts."""
    lines = ["| seed | L MSE x / y / psi | LRL MSE x / y / psi | reduction x / y / psi | steady reduction "
             "x / y / psi | diverged L / LRL |", "|---|---|---|---|---|---|"]
    L, LRL, ps = res["rows"]["L"]["per_seed"], res["rows"]["LRL"]["per_seed"], res["lrl_reduction_per_seed"]
    for i, seed in enumerate(res["seeds"]):
        def three(s):
            return " / ".join("n/a" if s["mse"][a] is None else f"{s['mse'][a]:.3g}" for a in AXES)

        def red(m):
            return " / ".join(pct(ps[m][a]["per_seed"][i]) for a in AXES)

        lines.append(f"| {seed} | {three(L[i])} | {three(LRL[i])} | {red('mse')} | {red('mse_steady')} | "
                     f"{L[i]['diverged']} / {LRL[i]['diverged']} |")
    return lines


def _pm(d: dict) -> str:
    return pct(d["mean"]) + (f" ± {100 * d['ci95']:.1f}" if d["ci95"] is not None else "")


def markdown(res: dict) -> str:
    """The report."""
    st = res["settings"]
    n_seeds, n_roll = len(res["seeds"]), res["eval_rollouts"]
    lines = [f"# Table 1 reproduction ({res['preset']} preset)", "",
             f"Command: `{res['command']}`  ", f"Wall time: {res['wall_s']['total']:.0f} s in all "
             f"(training {res['wall_s']['train']:.0f} s for {n_seeds} seeds in one vmapped program"
             + (f", TD3 alone {res['wall_s']['td3_alone']:.0f} s" if "td3_alone" in res["wall_s"] else "")
             + f", evaluation and figures {res['wall_s']['eval']:.0f} s), JAX backend `{res['backend']}`.", "",
             f"MSE per axis over the held-out rollouts of each seed (`evaluation.eval_key(seed)`, {n_roll} rollouts "
             f"per seed and controller, diverged rollouts excluded from the means), then mean ± 95% CI (Student t) "
             f"across the {n_seeds} per-seed means. Whole horizon: 0-{st['eval_horizon_s']:g} s; steady state: "
             f"{st['steady_window_s'][0]:g}-{st['steady_window_s'][1]:g} s. x, y in m², psi in rad².", ""]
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
    lines += ["Per seed (held-out rollouts of `eval_key(seed)`; a seed's MSE is over its non-diverged rollouts):", ""]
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
              f"- **oracle**: the same backstepping law with the true plant of each rollout and the true disturbance "
              f"fed forward (`controller=oracle`): the floor for any compensator.",
              f"- **L retuned**: the nominal law with uniform gains chosen from k1 x kv in {list(GAIN_GRID)}² on "
              f"{rt['tune_rollouts']} rollouts of the separate key `{rt['tune_key']}` ({rt['criterion']}); chosen "
              f"**k1 = {rt['chosen']['k1']:g}, kv = {rt['chosen']['kv']:g}** (k2 unchanged), then evaluated on "
              "the held-out keys like every other row. Grid (steady MSE sum, diverged):",
              "", "| k1 \\ kv | " + " | ".join(f"{v:g}" for v in GAIN_GRID) + " |",
              "|---|" + "---|" * len(GAIN_GRID)]
    for k1 in GAIN_GRID:
        cells = []
        for kv in GAIN_GRID:
            g = next(g for g in rt["grid"] if g["k1"] == k1 and g["kv"] == kv)
            cells.append(("n/a" if g["steady_mse_sum"] is None else f"{g['steady_mse_sum']:.3g}")
                         + (f" ({g['diverged']} div)" if g["diverged"] else ""))
        lines.append(f"| {k1:g} | " + " | ".join(cells) + " |")
    if res.get("td3_alone"):
        ta = res["td3_alone"]
        lines += ["", f"- **TD3 alone**: `controller=none` under the same compensator, observation, action scale "
                  f"and training budget, seed 0 only. Result: **{td3_alone_verdict(res)}**. Without any control "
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
    lines += ["", "The full configuration is in `paper_table1.json` (`config`); seed 0's trained state (no replay "
              "buffer) is in `paper_seed0/` (`auvjax.checkpoint.load_policy`).", "",
              "## Figures", ""] + [f"- `{f}`" for f in res["figures"]]
    lines += ["", "Notes: the training curves are measured on the training episodes (random start phase and offset, "
              "exploration noise, the first chunk includes the warm-up with the nominal law plus noise), so their "
              "MSE is not the held-out MSE of the table. The paper's absolute MSEs are not reachable with its stated "
              "gains and disturbance (see /work/shared/paper/NOTES.md); the comparison is by reduction."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    """Train, evaluate, write the table, figures and checkpoint; print the table and the wall time."""
    args = parse(sys.argv[1:] if argv is None else argv)
    t_all = time.perf_counter()
    out = Path(args.out)
    if args.render_only:
        import json

        res = json.loads((out / "paper_table1.json").read_text())
        (out / "paper_table1.md").write_text(markdown(res))
        print("\n".join(main_table(res)))
        print(f"rewrote {out}/paper_table1.md from {out}/paper_table1.json")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    cfg = experiment_config(args.tiny)
    seeds = list(range(args.seeds))
    trainer = make_trainer(cfg)
    print(f"training {len(seeds)} seeds x {cfg.total_steps} vector steps x {cfg.num_envs} envs in one program "
          f"({jax.default_backend()})", file=sys.stderr, flush=True)
    t = time.perf_counter()
    state, metrics = jax.jit(jax.vmap(trainer.train, in_axes=(0, None)))(stack_keys(jax.random.key(s) for s in seeds),
                                                                           cfg)
    metrics = {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
    train_s = time.perf_counter() - t
    print(f"trained in {train_s:.1f} s", file=sys.stderr, flush=True)
    state0 = jax.tree.map(lambda x: x[0], state)
    checkpoint.save(out / "paper_seed0", state0, cfg, include_buffer=False)
    (out / "paper_seed0" / "run.json").write_text('{"seed": 0, "save_buffer": false}\n')
    actor = [jax.tree.map(lambda x, i=i: x[i], state.agent.actor_params) for i in seeds]
    del state

    t = time.perf_counter()
    per_seed = compare_seeds(cfg, actor, seeds, args.eval_rollouts)
    print(f"evaluated L and LRL ({time.perf_counter() - t:.1f} s)", file=sys.stderr, flush=True)
    rt = retune(cfg, args.tune_rollouts)
    fixed = fixed_law_rows(cfg, seeds, args.eval_rollouts, rt["chosen"])
    eval_s = time.perf_counter() - t

    rows = {"L": across_seeds([r["L"] for r in per_seed]), "LRL": across_seeds([r["LRL"] for r in per_seed]),
            "oracle": across_seeds(fixed["oracle"]), "retuned": across_seeds(fixed["retuned"])}
    labels = {"L": "L (nominal backstepping)", "LRL": "LRL (L + TD3)", "oracle": "oracle (true model + d fed forward)",
              "retuned": f"L retuned (k1={rt['chosen']['k1']:g}, kv={rt['chosen']['kv']:g})",
              "td3_alone": "TD3 alone (no nominal law, seed 0)"}
    wall = {"train": train_s}
    alone = None
    if not args.no_td3_alone:
        print("training TD3 alone (controller none, seed 0)", file=sys.stderr, flush=True)
        alone = td3_alone(cfg, args.eval_rollouts)
        rows["td3_alone"] = across_seeds([alone["summary"]])
        wall["td3_alone"] = alone["train_seconds"]
    t = time.perf_counter()
    figures = write_figures(cfg, actor[0], out, metrics, alone["training"] if alone else None)
    eval_s += time.perf_counter() - t
    wall["eval"] = eval_s
    wall["total"] = time.perf_counter() - t_all

    red = {name: reduction(rows["L"], row) for name, row in rows.items() if name != "L"}
    lrl_ps = {}
    for m in ("mse", "mse_steady"):
        lrl_ps[m] = {}
        for a in AXES:
            vals = [r["reduction"][m][a] for r in per_seed]  # None where undefined, kept so seeds line up
            mean, ci = mean_ci(np.asarray([v for v in vals if v is not None]))
            lrl_ps[m][a] = {"mean": mean, "ci95": ci, "per_seed": vals}
    beats = {m: {a: red["LRL"][m][a] is not None and red["LRL"][m][a] > PAPER_REDUCTION[a] for a in AXES}
             for m in ("mse", "mse_steady")}
    res = {"preset": "tiny" if args.tiny else "paper", "command": command_line(), "backend": jax.default_backend(),
           "seeds": seeds, "eval_rollouts": args.eval_rollouts, "settings": open_settings(cfg),
           "config": checkpoint.config_to_dict(cfg), "rows": rows, "labels": labels, "reduction_vs_L": red,
           "lrl_reduction_per_seed": lrl_ps, "beats_paper": beats,
           "paper": {"table1": PAPER_TABLE1, "reduction": PAPER_REDUCTION}, "retune": rt,
           "td3_alone": None if alone is None else {k: v for k, v in alone.items() if k != "training"},
           "training": {"chunk_vector_steps": ((np.arange(cfg.num_chunks) + 1) * cfg.chunk_steps).tolist(),
                        "per_seed": {k: metrics[k] for k in TRAIN_METRICS},
                        "td3_alone": None if alone is None else alone["training"]},
           "figures": figures, "checkpoint": "paper_seed0", "wall_s": wall}
    write_json(out / "paper_table1.json", res)
    md = markdown(res)
    (out / "paper_table1.md").write_text(md)
    print("\n".join(main_table(res)))
    print("reduction L -> LRL: " + "  ".join(f"{a} {pct(red['LRL']['mse'][a])}" for a in AXES) + "  steady: "
          + "  ".join(f"{a} {pct(red['LRL']['mse_steady'][a])}" for a in AXES) + "   (paper: 55 / 71 / 67 %)")
    print(f"wall time {wall['total']:.1f} s (training {train_s:.1f} s); wrote {out}/paper_table1.md, .json, "
          f"{len(figures)} figures and {out}/paper_seed0/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
