"""Robustness of a trained compensator, without retraining: L against LRL off the training conditions.

    python experiments/robustness.py [--run DIR] [--tiny] [--out experiments/results] [--eval-rollouts N]
                                     [--devices K] [--compile-cache DIR|off]

--run DIR loads a trained compensator (`auvjax.checkpoint.load_policy`, e.g. the `paper_seed<first seed>/` folder
that paper_table1.py writes); without it one paper-preset seed (tiny preset with --tiny) is trained first with
`auvjax.train.run`. L and LRL are then evaluated on the same scenarios, drawn from the policy seed's TEST stream
(`auvjax.streams.stream_key(seed, "test")`: never used to train or to choose anything), under
  * model error eps_mass = eps_damp = eps for eps in EPS (error_mode uniform), and the signed corners
    (error_mode plus / minus) at the training eps;
  * a disturbance amplitude x frequency grid: the paper's d(t) = [200 sin t, 600 cos t, 10 sin t + 10 cos t] with
    its amplitudes scaled by A and its frequency 1 rad/s replaced by f: the deterministic `sinusoid` component
    (sin_random=False, sin_amp = A x PAPER_AMP, sin_phase = PAPER_PHASE, sin_freq_low = sin_freq_high = f);
  * unseen references (tangent-circle, lemniscate, line) besides the training circle,
and `robustness.md`/`.json` and heat maps are written to --out. Each condition is compared paired
(`auvjax.stats.paired`: a scenario that diverged under L or LRL is left out for both): the median of the
per-rollout MSE ratios LRL/L with its quartiles, the ratio of the means over the kept scenarios, and the outcome
counts (`auvjax.outcomes.OUTCOMES`) of each controller over all scenarios. --out is checked writable before any
work. Every condition's rollouts are split over `--devices` (by default the host's cores, or the largest number
below them that divides --eval-rollouts; an explicit K must divide it; results equal one device's to float
rounding).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from common import (METRICS, check_runs, command_line, grid_rollouts, ratio_str, split_cells,  # noqa: E402
                    stack_keys)

from auvjax import cli, files, report, sharding  # noqa: E402

from auvjax.checkpoint import RUN, load_policy, load_run  # noqa: E402
from auvjax.evaluation import compensator, eval_sim  # noqa: E402
from auvjax.metrics import AXES  # noqa: E402
from auvjax.outcomes import OUTCOMES  # noqa: E402
from auvjax.rollout import per_axis_text  # noqa: E402
from auvjax.stats import paired, summarize  # noqa: E402
from auvjax.streams import stream_key  # noqa: E402

EPS = (0.0, 0.1, 0.2, 0.3, 0.5)
AMP_SCALES = (0.0, 0.5, 1.0, 1.5, 2.0)
FREQS = (0.25, 0.5, 1.0, 2.0)
REFERENCES = ("circle", "tangent-circle", "lemniscate", "line")
# The paper's d(t) written as amp * sin(f t + phase): 200 sin t, 600 cos t = 600 sin(t + pi/2),
# 10 sin t + 10 cos t = 10 sqrt(2) sin(t + pi/4).
PAPER_AMP = (200.0, 600.0, 10.0 * math.sqrt(2.0))
PAPER_PHASE = (0.0, 0.5 * math.pi, 0.25 * math.pi)
PROG = "python experiments/robustness.py"


def paired_ratios(base: tuple, learned: tuple) -> dict:
    """Paired LRL/L of one cell (`stats.paired`): `n`, `excluded`, and per metric the ratio quartiles and `of_means`."""
    pair = paired({"L": base, "LRL": learned}, base="L")
    vs = pair["vs_base"]["LRL"]
    out = {"n": pair["n"], "excluded": pair["excluded"]}
    for name, block in zip(METRICS, (vs, vs["steady"])):
        out[name] = {**block["ratio"], "of_means": {a: None if r is None else 1.0 - r
                                                   for a, r in block["reduction_of_means"].items()}}
    return out


def parse(argv) -> argparse.Namespace:
    """Command-line options."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--run", default=None, metavar="DIR", help="trained run folder (load_policy); default: train one")
    p.add_argument("--tiny", action="store_true", help="smoke-test size (tiny preset when training, few rollouts)")
    p.add_argument("--out", default="experiments/results",
                   help="output folder, checked writable before any work [experiments/results]")
    p.add_argument("--eval-rollouts", type=cli.bounded(int, 1, 1 << 20), default=None,
                   help="rollouts per condition (1 to 1048576) [256; --tiny: 4]")
    p.add_argument("--seed", type=cli.bounded(int, 0, 2**31 - 1), default=None,
                   help="seed of the test stream stream_key(seed, 'test') (and of the training without --run) "
                        "[the run's seed from run.json, else 0]")
    cli.add_devices_flag(p, what="--eval-rollouts")
    cli.add_compile_cache_flag(p)
    args = p.parse_args(argv)
    args.eval_rollouts = args.eval_rollouts or (4 if args.tiny else 256)
    if args.run:
        check_runs(p, [args.run])
    return args


class Evaluator:
    """L and LRL on the same scenarios, one jitted grid program per controller and static configuration."""

    def __init__(self, policy, horizon: float, key, num_rollouts: int, mesh=None):
        self.cfg = policy.config
        self.sim = eval_sim(self.cfg.env, horizon)
        self.comp = compensator(self.cfg.env, self.cfg.td3, policy.actor_params)
        self.key, self.n, self.mesh = key, num_rollouts, mesh

    def grid(self, sim_of, cells: dict) -> list[dict]:
        """Per cell: L and LRL summaries over all scenarios and their paired ratios (`paired_ratios`).

        L and LRL are one program: every cell runs twice, with the compensator's output times gate 0 (L: the
        correction is exactly zero) and gate 1 (LRL), on the same key.
        """
        size = len(next(iter(cells.values())))
        cells = {k: jnp.asarray(v, jnp.float32) for k, v in cells.items()}
        both = {k: jnp.concatenate([v, v]) for k, v in cells.items()}
        both["gate"] = jnp.repeat(jnp.asarray([0.0, 1.0], jnp.float32), size)
        keys = stack_keys([self.key] * (2 * size))

        def comp_of(cell):
            return lambda meas: cell["gate"].astype(meas.nu.dtype) * self.comp(meas)

        res = split_cells(*grid_rollouts(sim_of, self.n, comp_of, self.cfg.env.action_scale, self.mesh)(both, keys))
        base, learned = res[:size], res[size:]
        return [{"L": summarize(*b), "LRL": summarize(*lr), "paired": paired_ratios(b, lr)}
                for b, lr in zip(base, learned)]


def model_error_rows(ev: Evaluator) -> list[dict]:
    """eps sweep (uniform) and the signed corners at the training eps."""
    sim, plant = ev.sim, ev.sim.plant

    def sim_of(c):
        return sim.replace(plant=plant.replace(eps_mass=c["eps"], eps_damp=c["eps"], error_mode="uniform"))

    rows = [dict(r, label=f"eps {e:g} uniform", eps_mass=e, eps_damp=e, error_mode="uniform")
            for e, r in zip(EPS, ev.grid(sim_of, {"eps": list(EPS)}))]
    for mode in ("plus", "minus"):
        corner = sim.replace(plant=plant.replace(error_mode=mode))
        (r,) = ev.grid(lambda _, s=corner: s, {"dummy": [0.0]})
        sign = "+" if mode == "plus" else "-"
        rows.append(dict(r, label=f"{mode} corner (mass {sign}{plant.eps_mass:g}, damping {sign}{plant.eps_damp:g})",
                         eps_mass=plant.eps_mass, eps_damp=plant.eps_damp, error_mode=mode))
    return rows


def disturbance_rows(ev: Evaluator) -> list[dict]:
    """Amplitude scale x frequency grid of the paper-shaped sinusoidal disturbance (paper component off).

    The `sinusoid` component with sin_random=False: every rollout gets exactly amplitude A x PAPER_AMP and phase
    PAPER_PHASE, and sin_freq_low = sin_freq_high = f fixes the frequency, so the force is
    A [200 sin ft, 600 cos ft, 10 sin ft + 10 cos ft] (A = f = 1 is the `paper` component; the report checks it).
    """
    sim, dist = ev.sim, ev.sim.disturbance
    pairs = [(a, f) for a in AMP_SCALES for f in FREQS]
    paper_amp = jnp.asarray(PAPER_AMP, jnp.float32)
    fixed = dist.replace(disturbance="sinusoid", sin_random=False, sin_phase=PAPER_PHASE)

    def sim_of(c):
        return sim.replace(disturbance=fixed.replace(sin_amp=c["amp"] * paper_amp, sin_freq_low=c["freq"],
                                                     sin_freq_high=c["freq"]))

    res = ev.grid(sim_of, {"amp": [a for a, _ in pairs], "freq": [f for _, f in pairs]})
    return [dict(r, label=f"A {a:g}, f {f:g} rad/s", amp_scale=a, freq=f) for (a, f), r in zip(pairs, res)]


def reference_rows(ev: Evaluator) -> list[dict]:
    """The training reference and the unseen ones, training model error and disturbance."""
    rows = []
    for ref in REFERENCES:
        sim = ev.sim.replace(reference=ev.sim.reference.replace(reference=ref))
        (r,) = ev.grid(lambda _, s=sim: s, {"dummy": [0.0]})
        tag = " (training)" if ref == ev.sim.reference.reference else " (unseen)"
        rows.append(dict(r, label=ref + tag, reference=ref))
    return rows


def worse(groups: dict) -> list[str]:
    """Plain statements of every condition where LRL is worse than L: paired median ratio > 1, or more heading
    losses or divergences."""
    out = []
    for gname, rows in groups.items():
        for r in rows:
            med = {m: r["paired"][m]["median"] for m in METRICS}
            bad = [f"{'steady ' if m == 'mse_steady' else ''}{a} median x{med[m][a]:.3g}"
                   for m in METRICS for a in AXES if med[m][a] is not None and med[m][a] > 1.0]
            for name in ("heading_lost", "diverged"):
                if r["LRL"]["outcomes"][name] > r["L"]["outcomes"][name]:
                    bad.append(f"{name} L {r['L']['outcomes'][name]} vs LRL {r['LRL']['outcomes'][name]}")
            if r["paired"]["n"] == 0:
                bad.append("no scenario survived both controllers")
            if bad:
                out.append(f"{gname} / {r['label']}: " + "; ".join(bad))
    return out


def _ratio_cell(block: dict, a: str) -> str:
    """'median [q25, q75]' of one axis, the median bold where > 1."""
    if block["median"][a] is None:
        return "n/a"
    return f"{ratio_str(block['median'][a])} [{block['q25'][a]:.2g}, {block['q75'][a]:.2g}]"


def _counts(summary: dict) -> str:
    """Outcome counts 'tracked / heading_lost / diverged'."""
    return " / ".join(str(summary["outcomes"][name]) for name in OUTCOMES)


def table(rows: list[dict]) -> list[str]:
    """Markdown rows: paired median LRL/L [q25, q75] per axis (whole, steady; bold > 1), paired n, ratio of means,
    outcome counts of L and LRL, the control rates of L and LRL and the compensator's saturation fraction."""
    def row(r):
        pr = r["paired"]
        return [r["label"], pr["n"], *(_ratio_cell(pr[m], a) for m in METRICS for a in AXES),
                *(" / ".join(ratio_str(pr[m]["of_means"][a]) for a in AXES) for m in METRICS), _counts(r["L"]),
                _counts(r["LRL"]), per_axis_text(r["L"]["control_rate"], ".3g"),
                per_axis_text(r["LRL"]["control_rate"], ".3g"), per_axis_text(r["LRL"]["saturation_fraction"], ".2f")]

    return report.table(["condition", "n paired", "x", "y", "psi", "steady x", "steady y", "steady psi",
                         "of means x / y / psi", "steady of means x / y / psi", "L tracked / lost / div.",
                         "LRL tracked / lost / div.", "control rate L x / y / psi", "control rate LRL x / y / psi",
                         "LRL saturation x / y / psi"], map(row, rows))


def _heat(ax, mat, rows, cols, title):
    """log10(ratio) on a diverging map centred at ratio 1; cells annotated with the ratio."""
    import matplotlib.pyplot as plt

    m = np.array([[np.nan if v is None else v for v in row] for row in mat], np.float64)
    logm = np.log10(m)
    lim = max(0.3, float(np.nanmax(np.abs(logm)))) if np.isfinite(logm).any() else 1.0
    cmap = plt.get_cmap("RdBu_r").copy()
    cmap.set_bad("0.8")
    im = ax.imshow(np.ma.masked_invalid(logm), cmap=cmap, vmin=-lim, vmax=lim, aspect="auto")
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            dark = np.isfinite(logm[i, j]) and abs(logm[i, j]) > 0.55 * lim
            ax.text(j, i, "n/a" if not np.isfinite(m[i, j]) else f"{m[i, j]:.2g}", ha="center", va="center",
                    fontsize=7, color="white" if dark else "black")
    ax.set_xticks(range(len(cols)), cols, fontsize=7)
    ax.set_yticks(range(len(rows)), rows, fontsize=7)
    ax.set_title(title, fontsize=9)
    return im


def plot_disturbance(rows: list[dict], path: Path) -> None:
    """Heat maps of the paired median LRL/L per axis over amplitude scale x frequency (whole horizon, steady)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(14, 8), layout="constrained")
    for i, m in enumerate(METRICS):
        for j, a in enumerate(AXES):
            mat = [[next(r for r in rows if r["amp_scale"] == A and r["freq"] == f)["paired"][m]["median"][a]
                    for f in FREQS] for A in AMP_SCALES]
            im = _heat(axes[i, j], mat, [f"A={A:g}" for A in AMP_SCALES], [f"f={f:g}" for f in FREQS],
                       f"{'steady ' if i else ''}MSE {a}: paired median LRL / L")
            axes[i, j].set_xlabel("frequency [rad/s]", fontsize=8)
            axes[i, j].set_ylabel("amplitude scale", fontsize=8)
    fig.colorbar(im, ax=axes, shrink=0.6, label="log10(median LRL / L)  (red: LRL worse)")
    fig.suptitle("disturbance A x paper amplitudes (200, 600, 14.1) at frequency f (training: A=1, f=1)")
    report.write_figure(path, fig, dpi=110)
    plt.close(fig)


def plot_rows(rows: list[dict], path: Path, title: str) -> None:
    """Heat map of the paired median LRL/L: conditions x (axis, whole / steady)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [f"{'steady ' if m == 'mse_steady' else ''}{a}" for m in METRICS for a in AXES]
    mat = [[r["paired"][m]["median"][a] for m in METRICS for a in AXES] for r in rows]
    fig, ax = plt.subplots(figsize=(9, 0.5 * len(rows) + 2))
    im = _heat(ax, mat, [r["label"] for r in rows], cols, title)
    fig.colorbar(im, ax=ax, label="log10(median LRL / L)  (red: LRL worse)")
    fig.tight_layout()
    report.write_figure(path, fig, dpi=110)
    plt.close(fig)


def load_or_train(args) -> tuple[Path, object, int]:
    """The policy to test: --run, or one trained here with auvjax.train.run."""
    if args.run:
        run_dir = Path(args.run)
        seed = args.seed
        if seed is None and (run_dir / RUN).exists():
            try:
                seed = load_run(run_dir)["seed"]
            except files.FileFormatError as err:
                cli.fail(PROG, f"argument --run: {err}; pass --seed")
        try:
            return run_dir, load_policy(run_dir, memoryless=True), 0 if seed is None else seed
        except files.FileFormatError as err:
            cli.fail(PROG, f"argument --run: {err}")
    from auvjax.train import preset_config, run

    cfg = preset_config("tiny" if args.tiny else "paper-td3")
    if args.tiny:  # a steady window inside the tiny 2 s evaluation horizon
        cfg = cfg.replace(env=cfg.env.replace(sim=cfg.env.sim.replace(steady_t0=0.5 * cfg.eval_horizon)))
    seed = args.seed or 0
    run_dir = Path(args.out) / f"robustness_train_seed{seed}"
    print(f"training one {'tiny' if args.tiny else 'paper'}-preset seed into {run_dir}", file=sys.stderr, flush=True)
    run(cfg, run_dir, seed, progress=False)
    return run_dir, load_policy(run_dir), seed


def markdown(res: dict) -> str:
    """The report."""
    tc = res["training_conditions"]
    ck = res["checks"]["fixed_sinusoid_vs_paper"]
    lines = report.header(
        "Robustness of the trained compensator (no retraining)", res["command"],
        f"Policy: `{res['run']}`; scenarios from the test stream `{res['key']}` (never used to train or choose), "
        f"{res['eval_rollouts']} rollouts per condition, the same scenarios for L and LRL; horizon "
        f"{res['horizon_s']:g} s, steady window {res['steady_window_s'][0]:g}-{res['steady_window_s'][1]:g} s; "
        f"wall time {res['wall_s']['total']:.0f} s.", prov=res.get(report.KEY))
    lines += [f"Training conditions: model error eps_mass {tc['eps_mass']:g}, eps_damp {tc['eps_damp']:g} "
             f"({tc['error_mode']}), disturbance `{tc['disturbance']}` (gain {tc['paper_gain']:g}), reference "
             f"`{tc['reference']}`, start `{tc['start']}`.", "",
             "Paired comparison (`auvjax.stats.paired`): a scenario that diverged under L or LRL is left out for "
             "both (`n paired` scenarios kept). The axis columns give the **median of the per-rollout MSE ratios "
             "LRL / L** with its quartiles [q25, q75] (below 1: the compensator helps; **bold**: it hurts); `of "
             "means` is the ratio of the mean MSEs over the same kept scenarios. The last two columns count each "
             "controller's outcomes over all scenarios (`auvjax.outcomes`): tracked / heading_lost (the heading "
             "slipped past pi or its steady RMS exceeded the bound) / diverged (non-finite state, |u|, |v| or |r| "
             "beyond the bound, or position error beyond the bound).", "",
             "## Where the compensator makes things worse", "",
             "Paired median ratio above 1, or more heading losses or divergences under LRL than under L:", ""]
    lines += [f"- {w}" for w in res["worse"]] or ["- nowhere in these conditions."]
    lines += ["", "## Model error (eps_mass = eps_damp = eps; corners at the training eps)", "",
              "With error_mode plus/minus and eps = 0 the true plant is the same in every rollout and the "
              "disturbance is deterministic, so all rollouts of those rows are identical.", ""]
    lines += table(res["model_error"])
    lines += ["", "## Disturbance amplitude x frequency", "",
              "What was run: the paper component off, the `sinusoid` component on and deterministic "
              "(sin_random = false: every rollout gets exactly sin_amp and sin_phase) with sin_amp = "
              f"A x {tuple(round(v, 2) for v in PAPER_AMP)} (N, N, N m), sin_phase = (0, pi/2, pi/4) and "
              "sin_freq_low = sin_freq_high = f, so the force is A [200 sin ft, 600 cos ft, 10 sin ft + 10 cos ft], "
              "i.e. the paper's d(t) with its amplitudes scaled by A and its 1 rad/s replaced by f. (With the "
              "default sin_random = true the component would draw amplitude U(0, sin_amp) and a random phase per "
              "rollout.) Model error and reference as in training. "
              "Check: the cell A = 1, f = 1 against the `paper` component (training reference row) gives max "
              "relative MSE difference " + ("n/a" if ck["max_rel_diff"] is None else f"{ck['max_rel_diff']:.1e}")
              + " over L and LRL and the three axes (float32 rounding of sin(ft + pi/2) against cos(ft), amplified "
              "over the horizon by the lightly damped heading loop).", ""]
    lines += table(res["disturbance"])
    lines += ["", "## References (training model error and disturbance)", ""]
    lines += table(res["reference"])
    lines += ["", "## Figures", ""] + [f"- `{f}`" for f in res["figures"]]
    return report.document(lines)


def main(argv=None) -> int:
    """Evaluate, write robustness.md/.json and the heat maps, print the summary."""
    args = parse(sys.argv[1:] if argv is None else argv)
    t_all = time.perf_counter()
    cli.use_compile_cache(args.compile_cache, PROG)
    devices = cli.split_devices(PROG, args.devices, {"--eval-rollouts": args.eval_rollouts})  # before any JAX op
    out = cli.output_dir(PROG, "--out", args.out)
    run_dir, policy, seed = load_or_train(args)
    cfg = policy.config
    ev = Evaluator(policy, cfg.eval_horizon, stream_key(seed, "test"), args.eval_rollouts,
                   sharding.rollout_mesh(args.eval_rollouts, devices))
    sim = ev.sim
    print(f"evaluating L and LRL of {run_dir} on {args.eval_rollouts} rollouts per condition of the test stream "
          f"of seed {seed}", file=sys.stderr, flush=True)
    groups = {"reference": reference_rows(ev), "model_error": model_error_rows(ev),
              "disturbance": disturbance_rows(ev)}
    nominal = groups["reference"][REFERENCES.index(sim.reference.reference)] \
        if sim.reference.reference in REFERENCES else None
    cell = next(r for r in groups["disturbance"] if r["amp_scale"] == 1.0 and r["freq"] == 1.0)
    diffs = [abs(cell[c]["mse"][a] - nominal[c]["mse"][a]) / abs(nominal[c]["mse"][a])
             for c in ("L", "LRL") for a in AXES
             if nominal is not None and nominal[c]["mse"][a] and cell[c]["mse"][a] is not None]
    figures = ["robustness_disturbance.png", "robustness_model_error.png", "robustness_references.png"]
    res = {"command": command_line(), "run": str(run_dir), "seed": seed, "stream": "test",
           "key": f"stream_key({seed}, 'test')", "eval_rollouts": args.eval_rollouts,
           "devices": 1 if ev.mesh is None else ev.mesh.size,
           "horizon_s": cfg.eval_horizon, "steady_window_s": [sim.steady_t0, cfg.eval_horizon],
           "training_conditions": {"eps_mass": sim.plant.eps_mass, "eps_damp": sim.plant.eps_damp,
                                   "error_mode": sim.plant.error_mode, "disturbance": sim.disturbance.disturbance,
                                   "paper_gain": sim.disturbance.paper_gain, "reference": sim.reference.reference,
                                   "start": sim.start},
           "grids": {"eps": EPS, "amp_scales": AMP_SCALES, "freqs": FREQS, "references": REFERENCES,
                     "paper_amp": PAPER_AMP, "paper_phase": PAPER_PHASE},
           **groups, "worse": worse(groups),
           "checks": {"fixed_sinusoid_vs_paper": {"max_rel_diff": max(diffs) if diffs else None,
                                                  "cell": "A 1, f 1", "against": "reference circle (training)"}},
           "figures": figures}
    with cli.writing(PROG, "--out", out):
        plot_disturbance(groups["disturbance"], out / figures[0])
        plot_rows(groups["model_error"], out / figures[1], "model error: paired median LRL / L")
        plot_rows(groups["reference"], out / figures[2], "references: paired median LRL / L")
        res["wall_s"] = {"total": time.perf_counter() - t_all}
        report.write(out / "robustness.json", res, markdown, compact=True)
    print("\n".join(table(groups["model_error"])))
    print("\n".join(table(groups["reference"])))
    print("LRL worse than L in:\n  " + ("\n  ".join(res["worse"]) or "nowhere"))
    print(f"wall time {res['wall_s']['total']:.1f} s; wrote {out}/robustness.md, .json and {len(figures)} figures")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
