"""The heading bifurcation of the nominal law L: which drawn plants lose the heading on the paper circle, and why.

    python experiments/heading_bifurcation.py [--out experiments/results] [--rollouts 1024] [--seed 0] [--tiny]
                                              [--devices K] [--compile-cache DIR|off]

L alone on the `paper` preset's evaluation scenarios (`auvjax.train.preset_config("paper")`,
`auvjax.evaluation.eval_sim(cfg.env, cfg.eval_horizon)`), N rollouts drawn from the test stream
`auvjax.streams.stream_key(seed, "test")`. For each rollout: the Munk-coefficient error
delta(M_y - M_x) = (M_y - M_x)_true - (M_y - M_x)_nominal of its drawn plant (`auvjax.rollout.draw_batch` with the
same key, so the same plants the rollouts flew), its steady RMS heading error and its outcome (`auvjax.outcomes`).

The linearised threshold. The yaw equation is M_psi r_dot + (M_y - M_x) u v + D_r(r) r = N + d, and the law
cancels the NOMINAL Munk moment (M_y - M_x)_nom u v, so the closed loop keeps the residual -delta u v. On the circle
(psi_d = omega t) the vehicle moves sideways at U = radius * omega: with a heading offset theta = psi - psi_d,
u = U sin theta and v = U cos theta, so u v = (U^2 / 2) sin 2 theta ~ U^2 theta, and the residual acts as a yaw
stiffness delta U^2. With s = r - r_c = theta_dot + k1 theta (integral gain k2 neglected) the law gives
M_psi_true s_dot = -M_psi kv s + (M_psi - M_psi_true) r_c_dot - delta U^2 theta, i.e.
M_psi_true theta_ddot + M_psi (k1 + kv) theta_dot + (M_psi k1 kv + delta U^2) theta = 0 (a yaw-inertia error
only scales the inertia term). The loop's own stiffness M_psi k1 kv (nominal M_psi, psi-axis gains) is cancelled
when

    delta(M_y - M_x) < -M_psi k1 kv / U^2     (about -7.2 kg for the paper case: 28.7 kg m^2 / (2 m/s)^2),

and past it the heading runs off (a slip to the next turn, a held offset, or a divergence). With the integral gain
(Routh-Hurwitz on the cubic) the threshold moves further negative by a relative k2 (1 - kv / (k1 + kv)) / (k1 kv)
(0.5 % for the paper's k2 = 0.01). With independent uniform mass
errors delta = M_y b - M_x a, a, b ~ U(-eps_mass, eps_mass): its exact CDF gives the share of draws past the
threshold (`exact_share`), reported beside the empirical share.

Writes heading_bifurcation.png (steady RMS heading error against delta, by outcome), .json and .md to --out
(checked writable before any work). The rollouts are split over `--devices` (by default the host's cores, or the
largest number below them that divides --rollouts; results equal one device's to float rounding).
--tiny: 16 rollouts over 10 s with the steady window from 5 s (a smoke test).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from common import command_line  # noqa: E402

from auvjax import cli, report, sharding  # noqa: E402

from auvjax.evaluation import eval_sim  # noqa: E402
from auvjax.outcomes import OUTCOMES, count  # noqa: E402
from auvjax.rollout import draw_batch, make_rollout  # noqa: E402
from auvjax.stats import summarize  # noqa: E402
from auvjax.streams import stream_key  # noqa: E402
from auvjax.train import preset_config  # noqa: E402

TINY_HORIZON, TINY_STEADY_T0, TINY_ROLLOUTS = 10.0, 5.0, 16
PROG = "python experiments/heading_bifurcation.py"
COLORS = {"tracked": "tab:blue", "heading_lost": "tab:orange", "diverged": "tab:red"}


def parse(argv) -> argparse.Namespace:
    """Command-line options."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--out", default="experiments/results",
                   help="output folder, checked writable before any work [experiments/results]")
    p.add_argument("--rollouts", type=cli.bounded(int, 1, 1 << 22), default=None,
                   help=f"rollouts (1 to 4194304) [1024; --tiny: {TINY_ROLLOUTS}]")
    p.add_argument("--seed", type=cli.bounded(int, 0, 2**31 - 1), default=0,
                   help="seed of the test stream stream_key(seed, 'test') [0]")
    p.add_argument("--tiny", action="store_true", help=f"smoke-test size ({TINY_ROLLOUTS} rollouts, "
                   f"{TINY_HORIZON:g} s, steady window from {TINY_STEADY_T0:g} s)")
    cli.add_devices_flag(p, what="--rollouts")
    cli.add_compile_cache_flag(p)
    args = p.parse_args(argv)
    args.rollouts = args.rollouts or (TINY_ROLLOUTS if args.tiny else 1024)
    return args


def threshold(sim) -> dict:
    """The linearised instability threshold -M_psi k1 kv / U^2 on delta(M_y - M_x), and its ingredients."""
    m_psi, k1, kv = sim.plant.mass[2], sim.controller.k1[2], sim.controller.kv[2]
    speed = sim.reference.radius * sim.reference.omega
    return {"delta_kg": -m_psi * k1 * kv / speed**2, "m_psi": m_psi, "k1_psi": k1, "kv_psi": kv, "speed_U": speed,
            "radius": sim.reference.radius, "omega": sim.reference.omega,
            "formula": "delta(M_y - M_x) < -M_psi k1_psi kv_psi / (radius omega)^2"}


def munk_error(key, sim, n: int) -> np.ndarray:
    """delta(M_y - M_x) of each of the n plants `draw_batch(key, sim, n)` draws (the rollouts' plants)."""
    scen, _, _ = draw_batch(key, sim, n)
    true, nominal = np.asarray(scen.plant.mass, np.float64), np.asarray(sim.plant.mass, np.float64)
    return (true[1] - true[0]) - (nominal[1] - nominal[0])


def exact_share(limit: float, sim) -> float | None:
    """P(M_y b - M_x a < limit) for independent a, b ~ U(-eps_mass, eps_mass) (None unless uniform, eps > 0).

    The sum of U(-A, A) and U(-B, B) (A = M_y eps, B = M_x eps) has the CDF
    [h(t+A+B) - h(t+A-B) - h(t-A+B) + h(t-A-B)] / (8 A B) with h(x) = max(x, 0)^2.
    """
    eps = sim.plant.eps_mass
    if sim.plant.error_mode != "uniform" or eps <= 0:
        return None
    A, B = sim.plant.mass[1] * eps, sim.plant.mass[0] * eps
    h = lambda x: max(x, 0.0) ** 2
    return (h(limit + A + B) - h(limit + A - B) - h(limit - A + B) + h(limit - A - B)) / (8 * A * B)


def psi_mse(summary: dict) -> dict:
    """Mean and median psi MSE of L over all non-diverged rollouts and over the tracked ones."""
    tr = summary["tracked"]
    return {"non_diverged": {"n": summary["num_rollouts"] - summary["diverged"], "mean": summary["mse"]["psi"],
                             "median": summary["mse_median"]["psi"]},
            "tracked": {"n": tr["n"], "mean": tr["mse"]["psi"], "median": tr["mse_median"]["psi"]}}


def plot(res: dict, path: Path) -> None:
    """Steady RMS heading error (log) against delta(M_y - M_x) by outcome, the threshold and heading_rms_max."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = res["per_rollout"]
    delta = np.asarray(data["delta_my_mx"], np.float64)
    rms = np.asarray(data["rmse_steady_psi"], np.float64)
    outcome = np.asarray(data["outcome"])
    lim, rms_max = res["threshold"]["delta_kg"], res["heading_rms_max"]
    shown = rms[(outcome != OUTCOMES.index("diverged")) & np.isfinite(rms) & (rms > 0)]
    top = 2.0 * max([rms_max] + shown.tolist())
    fig, ax = plt.subplots(figsize=(8, 5), layout="constrained")
    for code, name in enumerate(OUTCOMES):
        sel = outcome == code
        share = res["outcome_shares"][name]
        if name == "diverged":  # no settled heading error: drawn at the top
            ax.scatter(delta[sel], np.full(sel.sum(), top), s=14, marker="^", c=COLORS[name],
                       label=f"diverged {100 * share:.1f} % (drawn at the top)")
        else:
            ax.scatter(delta[sel], rms[sel], s=8, alpha=0.6, c=COLORS[name], label=f"{name} {100 * share:.1f} %")
    ax.axvline(lim, color="k", ls="--", lw=1,
               label=f"threshold {lim:.2f} kg = -M_psi k1 kv / U^2")
    ax.axhline(rms_max, color="0.4", ls=":", lw=1, label=f"heading_rms_max {rms_max:g} rad")
    sh = res["share_past_threshold"]
    exact = "" if sh["exact_uniform"] is None else f" (exact for uniform errors {100 * sh['exact_uniform']:.1f} %)"
    ax.set_yscale("log")
    ax.set_xlabel("delta(M_y - M_x) = (M_y - M_x)_true - (M_y - M_x)_nominal [kg]")
    ax.set_ylabel("steady RMS heading error [rad]")
    ax.set_title(f"nominal law L, paper preset, {res['rollouts']} draws of {res['key']}\n"
                 f"past the threshold: {100 * sh['empirical']:.1f} % of the draws{exact}", fontsize=10)
    ax.legend(fontsize=8, loc="lower left")
    report.write_figure(path, fig, dpi=120)
    plt.close(fig)


def _counts_row(label: str, counts: dict) -> list:
    """One row of outcome counts and their total."""
    return [label, *(counts[n] for n in OUTCOMES), sum(counts.values())]


def markdown(res: dict) -> str:
    """The report."""
    th, sh, mse = res["threshold"], res["share_past_threshold"], res["psi_mse"]
    exact = "n/a" if sh["exact_uniform"] is None else f"{100 * sh['exact_uniform']:.1f} %"
    fmt = lambda v: "n/a" if v is None else f"{v:.3e}"
    lines = report.header(
        "Heading bifurcation of the nominal law L", res["command"],
        f"Scenarios: the `paper` preset's evaluation scenarios, {res['rollouts']} rollouts drawn from the test "
        f"stream `{res['key']}`; horizon {res['horizon_s']:g} s, steady window from {res['steady_window_s'][0]:g}"
        f" s; wall time {res['wall_s']:.0f} s.", prov=res.get(report.KEY))
    lines += ["The law cancels the nominal Munk moment (M_y - M_x) u v; moving sideways at U = radius omega on the "
             "circle, a heading offset theta gives u v ~ U^2 theta, so the error delta(M_y - M_x) of the drawn plant "
             "adds a yaw stiffness delta U^2 to the loop's own M_psi k1 kv (derivation in the script's docstring). "
             f"Linearised threshold: delta(M_y - M_x) < -M_psi k1 kv / U^2 = -{th['m_psi']:g} x {th['k1_psi']:g} x "
             f"{th['kv_psi']:g} / {th['speed_U']:g}^2 = **{th['delta_kg']:.3f} kg**.", "",
             f"Share of draws past the threshold: {100 * sh['empirical']:.1f} % empirical, {exact} exact for the "
             "independent uniform mass errors.", "",
             "## Outcomes by side of the threshold", ""]
    lines += report.table(["draws", *OUTCOMES, "total"],
                          [_counts_row(f"past (delta < {th['delta_kg']:.2f} kg)", res["outcomes_by_side"]["past"]),
                           _counts_row("within", res["outcomes_by_side"]["within"]),
                           _counts_row("all", res["outcomes"])])
    lines += ["", "## psi MSE of L", ""]
    lines += report.table(["rollouts", "n", "mean", "median"],
                          ([label, mse[k]["n"], fmt(mse[k]["mean"]), fmt(mse[k]["median"])]
                           for k, label in (("non_diverged", "all non-diverged"), ("tracked", "tracked only"))))
    lines += ["", f"Figure: `{res['figure']}`"]
    return report.document(lines)


def main(argv=None) -> int:
    """Simulate, write heading_bifurcation.png/.json/.md, print the summary."""
    args = parse(sys.argv[1:] if argv is None else argv)
    t_all = time.perf_counter()
    cli.use_compile_cache(args.compile_cache, PROG)
    devices = cli.split_devices(PROG, args.devices, {"--rollouts": args.rollouts})  # before any JAX operation
    out = cli.output_dir(PROG, "--out", args.out)
    cfg = preset_config("paper")
    sim = eval_sim(cfg.env, TINY_HORIZON if args.tiny else cfg.eval_horizon)
    if args.tiny:
        sim = sim.replace(steady_t0=TINY_STEADY_T0)
    key = stream_key(args.seed, "test")
    per, diverged, _ = make_rollout(sim, args.rollouts, mesh=sharding.rollout_mesh(args.rollouts, devices))(key)
    per, diverged = jax.device_get((per, diverged))
    delta = munk_error(key, sim, args.rollouts)
    outcome = np.asarray(per["outcome"])
    th = threshold(sim)
    past = delta < th["delta_kg"]
    counts = count(outcome)
    res = {"command": command_line(), "preset": "paper", "seed": args.seed, "stream": "test",
           "key": f"stream_key({args.seed}, 'test')", "rollouts": args.rollouts, "devices": devices,
           "horizon_s": sim.horizon,
           "steady_window_s": [sim.steady_t0, sim.horizon], "heading_rms_max": sim.heading_rms_max,
           "eps_mass": sim.plant.eps_mass, "error_mode": sim.plant.error_mode, "threshold": th,
           "share_past_threshold": {"empirical": float(past.mean()), "exact_uniform": exact_share(th["delta_kg"], sim)},
           "outcomes": counts, "outcome_shares": {n: c / args.rollouts for n, c in counts.items()},
           "outcomes_by_side": {"past": count(outcome, past), "within": count(outcome, ~past)},
           "psi_mse": psi_mse(summarize(per, diverged)),
           "per_rollout": {"delta_my_mx": delta, "rmse_steady_psi": np.asarray(per["rmse_steady"][2], np.float64),
                           "outcome": outcome},
           "figure": "heading_bifurcation.png"}
    with cli.writing(PROG, "--out", out):
        plot(res, out / res["figure"])
        res["wall_s"] = time.perf_counter() - t_all
        report.write(out / "heading_bifurcation.json", res, markdown, compact=True)
    sides = "; ".join(f"{side}: " + ", ".join(f"{n} {c}" for n, c in res["outcomes_by_side"][side].items())
                      for side in ("past", "within"))
    print(f"threshold delta(M_y - M_x) < {th['delta_kg']:.3f} kg; past it {100 * past.mean():.1f} % of "
          f"{args.rollouts} draws of {res['key']}\noutcomes {sides}\n"
          f"wall time {res['wall_s']:.1f} s; wrote {out}/heading_bifurcation.md, .json, .png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
