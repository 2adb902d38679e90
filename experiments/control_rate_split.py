"""Where a compensated run's control rate comes from: the rate of tau split into the compensator's part and the
nominal law's terms.

    python experiments/control_rate_split.py --run DIR [--run DIR ...] [--stream test] [--eval-rollouts 64]
                                             [--out experiments/results] [--name control_rate_split] [--tiny]

For each run: N scenarios of its evaluation simulation (`auvjax.evaluation.eval_sim`), drawn from
`stream_key(seed, stream)` with the run's own seed, flown by LRL (the run's compensator) and by the oracle, with
their trajectories recorded. Over the rollouts that did not diverge, per axis, the control rate
mean |x_k - x_{k-1}| / T (the `control_rate` of `auvjax.metrics`) of:
- `tau`: the applied (saturated) command, the figure `eval.json` reports;
- `compensator`: tau_extra, the compensator's part;
- `nominal`: the nominal law's tau, and its three terms (eq. 10 with the nominal model):
  `mass` M_hat (nu_c_dot - kv (nu - nu_c)), `coriolis` C_hat(nu) nu (its N component is the Munk moment
  (M_y - M_x) u v) and `damping` D_hat(nu) nu. The split is linear, so by the triangle inequality the terms' rates
  bound the nominal's, and the nominal's and the compensator's bound tau's (up to saturation);
and the rate mean |nu_k - nu_{k-1}| / T of u, v and r (how much the vehicle itself jitters). The oracle (true
model, true disturbance fed forward: the floor the goal of issue 12 measures against) gets `tau` and `nu`.
`bands`: where in frequency the jitter lives, over the steady window: the share of the power of the per-sample change
(x_k - x_{k-1}) / T in each band of BANDS [rad/s] (the paper's disturbance is at 1 rad/s), for nu and, for LRL, the
compensator's output.

`needed`: what the task asks of a compensator. On the oracle's own trajectory, the oracle's tau minus the nominal
law's tau at the same state is the correction that turns the nominal law into the oracle; per axis, its peak |.|
(median and largest over the rollouts) and the share of samples where it exceeds SATURATED_ACTION x action_scale
(the saturation fraction a compensator flying the oracle's path would show: the floor of the goal's saturation
bound at this action scale). `gains`: the Jacobians d tau / d nu of the compensator and of the nominal law along
LRL's path (how hard each pushes back on the velocity, and across the axes: the nominal law's d N / d u is the Munk
moment's (M_y - M_x) v). `modes`: the closed loop of LRL linearised at a few steady steps, its least damped
oscillatory mode and where it lives. All three computed for simulations without sensor noise (the trace holds the
true state).

Writes <name>.md and <name>.json to --out.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from common import check_report_args, command_line  # noqa: E402

from auvjax import cli, files, report  # noqa: E402
from auvjax import closed_loop as cl  # noqa: E402
from auvjax.checkpoint import load_policy, load_run  # noqa: E402
from auvjax.dynamics import Dnu, columns, coriolis  # noqa: E402
from auvjax.evaluation import eval_sim, oracle_sim  # noqa: E402
from auvjax.metrics import AXES, SATURATED_ACTION  # noqa: E402
from auvjax.plant import PlantState, nominal_params  # noqa: E402
from auvjax.rollout import Trace, draw_batch, make_rollout  # noqa: E402
from auvjax.streams import stream_key  # noqa: E402

PROG = "python experiments/control_rate_split.py"
NU = ("u", "v", "r")
TERMS = ("mass", "coriolis", "damping")
TINY_ROLLOUTS, TINY_HORIZON = 4, 2.0
BANDS = (0.0, 0.8, 1.2, 3.0, 6.0, 12.0, float("inf"))  # rad/s: around the paper's 1 rad/s disturbance, then up
MODE_MIN_W = 4.0  # rad/s: closed-loop modes turning faster than this (the paper's disturbance is at 1 rad/s)
MODE_GROUPS = {"eta": slice(0, 3), "nu": slice(3, 6), "z": slice(6, 9), "previous compensation": slice(9, 12)}
MODE_STEPS = 4  # steady steps per rollout at which the closed loop is linearised


def parse(argv) -> argparse.Namespace:
    """Command-line options; a run folder without a checkpoint is one line and exit 2."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--run", action="append", required=True, metavar="DIR", help="trained run folder (repeatable)")
    p.add_argument("--stream", choices=("validation", "test"), default="test",
                   help="key stream of the scenarios: validation while developing, test to report [test]")
    p.add_argument("--eval-rollouts", type=cli.bounded(int, 1, 1 << 16), default=None,
                   help=f"scenarios per run (1 to 65536) [64; --tiny: {TINY_ROLLOUTS}]")
    p.add_argument("--out", default="experiments/results",
                   help="output folder, checked writable before any work [experiments/results]")
    p.add_argument("--name", default="control_rate_split", help="file name of the report, without .md/.json")
    p.add_argument("--tiny", action="store_true", help=f"smoke-test size: {TINY_ROLLOUTS} scenarios, "
                   f"{TINY_HORIZON:g} s")
    cli.add_compile_cache_flag(p)
    args = p.parse_args(argv)
    args.eval_rollouts = args.eval_rollouts or (TINY_ROLLOUTS if args.tiny else 64)
    check_report_args(p, args.run, args.name)
    return args


def rate(x: np.ndarray, dt: float) -> np.ndarray:
    """Per axis, mean |x_k - x_{k-1}| / T over steps and rollouts of x with shape (steps, 3, N)."""
    return np.abs(np.diff(x, axis=0)).mean(axis=(0, 2)) / dt


def band_shares(x: np.ndarray, dt: float) -> np.ndarray:
    """Per axis, the share of the power of (x_k - x_{k-1}) / T (x: steps, 3, N; mean removed per rollout, power
    averaged over rollouts) in each band [BANDS[i], BANDS[i + 1]) of angular frequency [rad/s]: shape (3, bands)."""
    d = np.diff(x, axis=0) / dt
    power = (np.abs(np.fft.rfft(d - d.mean(axis=0), axis=0)) ** 2).mean(axis=2)  # (frequencies, 3)
    w = 2 * np.pi * np.fft.rfftfreq(d.shape[0], dt)
    per_band = np.stack([power[(w >= lo) & (w < hi)].sum(axis=0) for lo, hi in zip(BANDS[:-1], BANDS[1:])], axis=1)
    return per_band / np.maximum(per_band.sum(axis=1, keepdims=True), np.finfo(float).tiny)


def nominal_terms(model, nu: np.ndarray) -> dict[str, np.ndarray]:
    """The Coriolis and damping terms of the nominal law at the recorded nu (steps, 3, N), in float64; the mass term
    is the rest."""
    nu_axes_first = np.moveaxis(nu, 1, 0)  # (3, steps, N): the layout the dynamics functions broadcast against
    model = columns(model, nu_axes_first)
    back = lambda x: np.moveaxis(np.asarray(x, np.float64), 0, 1)
    return {"coriolis": back(coriolis(model.mass, nu_axes_first)), "damping": back(Dnu(model, nu_axes_first))}


def split(trace: Trace, dt: float, model=None, steady_t0: float = 0.0) -> dict:
    """The rates of one batch of recorded rollouts (the kept ones: not diverged at the end): the applied tau and nu,
    and the band shares of nu's jitter from `steady_t0` [s] on; with the nominal `model`, also the compensator's
    part (and its band shares), the nominal law's and its three terms."""
    kept = ~np.asarray(trace.diverged[-1])
    pick = lambda x: np.asarray(x, np.float64)[:, :, kept]
    axes = lambda v: dict(zip(AXES, map(float, v)))
    steady = np.asarray(trace.t)[:, 0] >= steady_t0
    bands = lambda x, names: dict(zip(names, band_shares(pick(x)[steady], dt).tolist()))
    parts = {}
    if model is not None:
        tau_nominal = pick(trace.tau_nominal)
        terms = nominal_terms(model, np.asarray(trace.nu)[:, :, kept])  # in the simulation's own precision
        terms = {"mass": tau_nominal - terms["coriolis"] - terms["damping"], **terms}
        parts = {"compensator": axes(rate(pick(trace.tau_extra), dt)), "nominal": axes(rate(tau_nominal, dt)),
                 "nominal_terms": {k: axes(rate(terms[k], dt)) for k in TERMS},
                 "compensator_bands": bands(trace.tau_extra, AXES)}
    return {"n": int(kept.sum()), "tau": axes(rate(pick(trace.tau), dt)), **parts,
            "nu": dict(zip(NU, map(float, rate(pick(trace.nu), dt)))), "nu_bands": bands(trace.nu, NU)}


def recorded_states(sim: cl.SimConfig, key, n: int, trace: Trace):
    """The loop states of a recorded rollout batch, rebuilt: (scenarios, initial state, z and the previous
    compensation per step), for the n scenarios `key` draws; the integral z by the loop's own update z <- z + T e,
    in its order."""
    if sim.sensors.sensor_noise:
        raise ValueError("recorded states are rebuilt for simulations without sensor noise")
    scen, state0, _ = draw_batch(key, sim, n)
    _, z = jax.lax.scan(lambda z, e: (z + sim.dt * e, z), state0.z, trace.e)
    prev = jnp.concatenate([state0.tau_extra[None], trace.tau_extra[:-1]])
    return scen, state0, z, prev


def state_at(state0, eta, nu, z, prev) -> cl.LoopState:
    """The loop state at one recorded step: the initial state with the recorded pose, velocity, integral and
    previous compensation."""
    return state0.replace(plant=PlantState(eta, nu, state0.plant.tau), z=z, tau_extra=prev)


def measurement_at(sim: cl.SimConfig, scen, state0, eta, nu, z, prev, t) -> cl.Measurement:
    """What the loop measured at one recorded step (batch last), from the rebuilt state."""
    return cl.measure(sim, scen, state_at(state0, eta, nu, z, prev), t)


def needed_correction(sim: cl.SimConfig, key, n: int, oracle: Trace) -> np.ndarray:
    """The oracle's recorded tau minus the nominal law's tau at the same recorded states (steps, 3, n), for the n
    scenarios `key` draws (those the oracle flew); `sim` is the simulation under the nominal law."""
    scen, state0, z, prev = recorded_states(sim, key, n, oracle)
    law = jax.jit(jax.vmap(lambda *a: measurement_at(sim, scen, state0, *a).tau_nominal))(
        oracle.eta, oracle.nu, z, prev, oracle.t[:, 0])  # t: (steps, n), one time per step
    return np.asarray(oracle.tau_nominal, np.float64) - np.asarray(law, np.float64)


def velocity_jacobians(sim: cl.SimConfig, key, n: int, trace: Trace, compensator):
    """Per recorded step and rollout (batch last): the compensation rebuilt from the recorded state, and the
    Jacobians d tau_extra / d nu of `compensator` and d tau_nominal / d nu of the nominal law (shape (steps, 3, 3,
    n): rows x, y, psi; columns u, v, r), through everything the measurement derives from nu."""
    scen, state0, z, prev = recorded_states(sim, key, n, trace)

    def one(scen_i, s0_i, eta, nu, z_k, prev_k, t):  # one rollout at one step: unbatched arrays
        meas = lambda v: measurement_at(sim, scen_i, s0_i, eta, v, z_k, prev_k, t)
        return (compensator(meas(nu)), jax.jacfwd(lambda v: compensator(meas(v)))(nu),
                jax.jacfwd(lambda v: meas(v).tau_nominal)(nu))

    batch = lambda tree: jax.tree.map(lambda x: -1 if x.ndim else None, tree)  # the shared time stays unbatched
    over_rollouts = jax.vmap(one, in_axes=(batch(scen), batch(state0), -1, -1, -1, -1, None), out_axes=-1)
    return jax.device_get(jax.jit(jax.vmap(lambda *a: over_rollouts(scen, state0, *a)))(
        trace.eta, trace.nu, z, prev, trace.t[:, 0]))


def feedback_gains(sim: cl.SimConfig, key, n: int, trace: Trace, compensator, steady) -> dict:
    """How hard the compensator and the nominal law push back on the velocity along the recorded path: the medians
    of `velocity_jacobians` over the `steady` steps and the kept rollouts, and the largest gap between the
    compensation rebuilt from the recorded states and the one flown (the rebuild's check)."""
    rebuilt, comp, law = velocity_jacobians(sim, key, n, trace, compensator)
    kept, steady = ~np.asarray(trace.diverged[-1]), np.asarray(steady)
    pick = lambda x: np.asarray(x, np.float64)[steady][..., kept]
    median = lambda x: {a: dict(zip(NU, map(float, row))) for a, row in zip(AXES, np.median(pick(x), axis=(0, 3)))}
    gap = float(np.abs(pick(rebuilt) - pick(trace.tau_extra)).max())
    return {"compensator": median(comp), "nominal": median(law), "rebuild_max_gap": gap}


def closed_loop_step(sim: cl.SimConfig, scen, state0, compensator, scale, t):
    """x_k -> x_k+1, one sample of one rollout's closed loop (unbatched) from mission step time t, the state
    x = [eta, nu, z, previous compensation / scale] (the compensation in action units, so that the states are of
    comparable size)."""

    def step(x):
        state = state_at(state0, x[0:3], x[3:6], x[6:9], x[9:12] * scale)
        meas = cl.measure(sim, scen, state, t)
        nxt = cl.advance(sim, scen, state, meas, cl.compensation(sim, state, compensator(meas)), jax.random.key(0))
        return jnp.concatenate([nxt.plant.eta, nxt.plant.nu, nxt.z, nxt.tau_extra / scale])

    return step


def oscillatory_modes(sim: cl.SimConfig, key, n: int, trace: Trace, compensator, action_scale, steps) -> dict:
    """The closed loop's least damped oscillatory mode above MODE_MIN_W rad/s at each of `steps` (recorded step
    indices) of each kept rollout: the eigenvalue of the Jacobian of `closed_loop_step` with the largest modulus
    |lambda| (per sample time; 1 is undamped) among those turning faster than MODE_MIN_W, its frequency, and where
    its eigenvector lives (the share of |v|^2 in eta, nu, z and the previous compensation); medians over the
    samples."""
    scen, state0, z, prev = recorded_states(sim, key, n, trace)
    scale = jnp.asarray(action_scale, trace.nu.dtype)
    kept = np.flatnonzero(~np.asarray(trace.diverged[-1]))
    take = lambda tree, i: jax.tree.map(lambda x: x[..., i] if x.ndim else x, tree)
    jac = jax.jit(lambda sc, s0, x, t: jax.jacfwd(closed_loop_step(sim, sc, s0, compensator, scale, t))(x))
    found = []
    for k in steps:
        for i in kept:
            x = jnp.concatenate([trace.eta[k][:, i], trace.nu[k][:, i], z[k][:, i], prev[k][:, i] / scale])
            w, v = np.linalg.eig(np.asarray(jac(take(scen, i), take(state0, i), x, trace.t[k, 0]), np.float64))
            freq = np.abs(np.angle(w)) / sim.dt
            fast = np.flatnonzero(freq > MODE_MIN_W)
            if fast.size:
                j = fast[np.argmax(np.abs(w[fast]))]
                share = np.abs(v[:, j]) ** 2 / np.sum(np.abs(v[:, j]) ** 2)
                found.append([np.abs(w[j]), freq[j], *[share[g].sum() for g in MODE_GROUPS.values()]])
    if not found:
        return {"samples": 0}
    med = np.median(np.asarray(found), axis=0)
    return {"samples": len(found), "modulus": float(med[0]), "frequency": float(med[1]),
            "share": dict(zip(MODE_GROUPS, map(float, med[2:])))}


def needed_summary(correction: np.ndarray, kept: np.ndarray, action_scale) -> dict:
    """Per axis over the kept rollouts: the median and largest peak |correction| and the share of samples with
    |correction| > SATURATED_ACTION x action_scale."""
    c = np.abs(correction[:, :, kept])
    peak = c.max(axis=0)  # (3, rollouts)
    over = c > SATURATED_ACTION * np.asarray(action_scale, np.float64)[None, :, None]
    axes = lambda v: dict(zip(AXES, map(float, v)))
    return {"n": int(kept.sum()), "action_scale": axes(action_scale), "peak_median": axes(np.median(peak, axis=1)),
            "peak_max": axes(peak.max(axis=1)), "share_over_scale": axes(over.mean(axis=(0, 2)))}


def one_run(policy, seed: int, stream: str, n: int, tiny: bool) -> dict:
    """LRL's split and the oracle's rates on n scenarios of the run's own seed and the given stream."""
    cfg = policy.config
    sim = eval_sim(cfg.env, TINY_HORIZON if tiny else cfg.eval_horizon)
    key = stream_key(seed, stream)
    model = nominal_params(sim.plant, sim.jdtype)
    _, _, lrl = make_rollout(sim, n, trajectory=True, compensator=policy.compensator)(key)
    _, _, floor = make_rollout(oracle_sim(sim), n, trajectory=True)(key)
    lrl, floor = jax.device_get((lrl, floor))
    t0 = min(sim.steady_t0, 0.5 * sim.horizon)  # a horizon shorter than the steady window (--tiny): its second half
    res = {"seed": seed, "key": f"stream_key({seed}, '{stream}')", "rollouts": n,
           "LRL": split(lrl, sim.dt, model, t0), "oracle": split(floor, sim.dt, steady_t0=t0), "bands_from_s": t0}
    if not sim.sensors.sensor_noise:
        res["needed"] = needed_summary(needed_correction(sim, key, n, floor), ~np.asarray(floor.diverged[-1]),
                                       cfg.env.action_scale)
        steady = np.asarray(lrl.t)[:, 0] >= t0
        res["gains"] = feedback_gains(sim, key, n, lrl, policy.compensator, steady)
        at = np.linspace(np.flatnonzero(steady)[0], len(steady) - 1, MODE_STEPS).astype(int)
        res["modes"] = oscillatory_modes(sim, key, n, lrl, policy.compensator, cfg.env.action_scale, at)
    return res


def markdown(res: dict) -> str:
    """The report: one table of rates per run."""
    g = lambda v: f"{v:.3g}"
    lines = report.header("Where the control rate comes from: tau split into the compensator and the nominal law's "
                          "terms", res["command"], f"Wall time {res['wall_s']:.0f} s; stream `{res['stream']}`.",
                          prov=res.get(report.KEY))
    lines += ["Control rate mean |x_k - x_{k-1}| / T per axis (x, y: N/s; psi: N m/s), over the rollouts that did not "
             "diverge. `nominal` = `mass` + `coriolis` + `damping` (eq. 10 with the nominal model; the N component of "
             "`coriolis` is the Munk moment (M_y - M_x) u v); tau = nominal + compensator before saturation. "
             "The last rows: the vehicle's own rate mean |nu_k - nu_{k-1}| / T (u, v: m/s^2; r: rad/s^2).", ""]
    for name, r in res["runs"].items():
        lrl, oracle = r["LRL"], r["oracle"]
        lines += [f"## `{name}` ({r['key']}; LRL kept {lrl['n']}, oracle kept {oracle['n']} of {r['rollouts']})", ""]
        rows = [("LRL: applied tau", lrl["tau"]), ("LRL: compensator", lrl["compensator"]),
                ("LRL: nominal law", lrl["nominal"])]
        rows += [(f"LRL: nominal, {k} term", lrl["nominal_terms"][k]) for k in TERMS]
        rows += [("oracle: applied tau", oracle["tau"])]
        lines += report.table(["rate", *AXES], [[label, *(g(v[a]) for a in AXES)] for label, v in rows]
                              + [[f"{label}: nu rate (u / v / r)", *(g(v[k]) for k in NU)]
                                 for label, v in (("LRL", lrl["nu"]), ("oracle", oracle["nu"]))])
        edges = [f"{lo:g}-{hi:g}" if hi != float("inf") else f">{lo:g}" for lo, hi in zip(BANDS[:-1], BANDS[1:])]
        lines += ["", f"Where the jitter lives: the share of the power of the per-sample change in each band [rad/s], "
                  f"from {r['bands_from_s']:g} s on.", "", "| signal | " + " | ".join(edges) + " |",
                  "|---|" + "---|" * len(edges)]
        rows = [(f"LRL: {k}", v) for k, v in lrl["nu_bands"].items()]
        rows += [(f"LRL: compensator {k}", v) for k, v in lrl["compensator_bands"].items()]
        rows += [(f"oracle: {k}", v) for k, v in oracle["nu_bands"].items()]
        lines += [f"| {label} | " + " | ".join(f"{x:.2f}" for x in v) + " |" for label, v in rows]
        if "gains" in r:
            gains = r["gains"]
            lines += ["", "How hard each pushes back on the velocity: d tau / d nu, median over the steps from "
                      f"{r['bands_from_s']:g} s on (x, y rows in N per m/s or N per rad/s; psi in N m per m/s or "
                      "N m per rad/s). The rebuilt compensation matches the flown one to "
                      f"{gains['rebuild_max_gap']:.2g} N.", "",
                      "| d tau / d nu | " + " | ".join(f"compensator d/d{k}" for k in NU) + " | "
                      + " | ".join(f"nominal law d/d{k}" for k in NU) + " |", "|---|" + "---|" * 6]
            lines += [f"| {a} | " + " | ".join(f"{gains['compensator'][a][k]:.3g}" for k in NU) + " | "
                      + " | ".join(f"{gains['nominal'][a][k]:.3g}" for k in NU) + " |" for a in AXES]
        if r.get("modes", {}).get("samples"):
            modes = r["modes"]
            lines += ["", f"The closed loop linearised (d x_k+1 / d x_k, x = eta, nu, z and the previous compensation "
                      f"in action units) at {MODE_STEPS} steady steps of each kept rollout: its least damped mode "
                      f"turning faster than {MODE_MIN_W:g} rad/s, medians over {modes['samples']} samples: modulus "
                      f"{modes['modulus']:.3f} per sample time (1: undamped), {modes['frequency']:.1f} rad/s; "
                      "its eigenvector's share in " + ", ".join(f"{g} {v:.2f}" for g, v in modes["share"].items())
                      + "."]
        if "needed" in r:
            need = r["needed"]
            lines += ["", f"What the task needs of a compensator (the oracle's tau minus the nominal law's on the "
                      f"oracle's path, {need['n']} rollouts): a compensator flying this path would saturate "
                      f"(|a| > {SATURATED_ACTION:g}) the share of samples below.", "",
                      "| needed correction | x | y | psi |", "|---|---|---|---|"]
            rows = [("action scale", need["action_scale"]), ("peak, median over rollouts", need["peak_median"]),
                    ("peak, largest", need["peak_max"]), ("share of samples over the scale", need["share_over_scale"])]
            lines += [f"| {label} | " + " | ".join(g(v[a]) for a in AXES) + " |" for label, v in rows]
        lines.append("")
    return report.document(lines)


def main(argv=None) -> int:
    """Fly each run's LRL and the oracle, write <name>.md/.json, print the report."""
    args = parse(sys.argv[1:] if argv is None else argv)
    t_all = time.perf_counter()
    cli.use_compile_cache(args.compile_cache, PROG)
    out = cli.output_dir(PROG, "--out", args.out)
    try:  # every run loads before any work: a corrupt one is one line, not a traceback after the others
        loaded = {run: (load_policy(run, memoryless=True), load_run(Path(run))["seed"]) for run in args.run}
    except files.FileFormatError as err:
        cli.fail(PROG, f"argument --run: {err}")
    res = {"command": command_line(), "stream": args.stream,
           "runs": {run: one_run(policy, seed, args.stream, args.eval_rollouts, args.tiny)
                    for run, (policy, seed) in loaded.items()}}
    res["wall_s"] = time.perf_counter() - t_all
    with cli.writing(PROG, "--out", out):
        res = report.write(out / f"{args.name}.json", res, markdown, compact=True)
    print(markdown(res))
    print(f"wrote {out / args.name}.md and .json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
