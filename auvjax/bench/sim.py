"""`python -m auvjax.bench sim`: closed-loop env-steps/s of `rollout.make_rollout` against the NumPy per-step loop
of experiments/numpy_reference.py, over batch sizes and devices (the package docstring says what it measures)."""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

from auvjax import cli
from auvjax import closed_loop as cl
from auvjax import rollout, sharding
from auvjax.bench.report import environment, load_average, write_json
from auvjax.config import config_to_dict

ROOT = Path(__file__).resolve().parents[2]


MAX_BATCH, MAX_STEPS = 1 << 22, 10**7  # the rollout CLI's --num-rollouts bound; 10^7 steps of the paper's loop


def _int_list(name):
    def parse(text):
        wanted = f"expected comma-separated integers from 1 to {MAX_BATCH}, got {text!r}"
        try:
            values = [int(p) for p in text.split(",") if p.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(wanted) from None
        if not values or min(values) < 1 or max(values) > MAX_BATCH:
            raise argparse.ArgumentTypeError(wanted)
        return values
    return parse


def best_of(fn, repeats: int) -> tuple[float, list[float]]:
    """Best and all wall times of `repeats` calls of fn()."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times), times


def load_numpy_reference():
    """experiments/numpy_reference.py as a module (experiments/ is not a package)."""
    path = ROOT / "experiments" / "numpy_reference.py"
    spec = importlib.util.spec_from_file_location("numpy_reference", path)
    if spec is None or not path.exists():
        raise FileNotFoundError(f"{path} not found")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("numpy_reference", module)
    spec.loader.exec_module(module)
    return module


SIM_FULL = dict(jax_n=[1, 256, 4096, 16384], jax_steps=1000, numpy_n=[1, 256, 4096], numpy_steps=200,
                check_steps=300, repeats=3)
SIM_QUICK = dict(jax_n=[1, 16], jax_steps=20, numpy_n=[1, 16], numpy_steps=10, check_steps=20, repeats=3)


def sim_config(steps: int) -> cl.SimConfig:
    """The benchmark's closed loop: paper disturbance and model error, on-reference start, dt 0.1, float32."""
    base = cl.SimConfig(start="on-reference", dt=0.1, dtype="float32")
    return base.replace(horizon=steps * base.dt, disturbance=base.disturbance.replace(disturbance="paper"))


def _numpy_settings(npr, cfg: cl.SimConfig):
    ref, ctl = cfg.reference, cfg.controller
    if ref.reference not in ("circle", "tangent-circle"):
        raise ValueError("the NumPy reference implements the circle references only")
    return npr.Settings(dt=cfg.dt, radius=ref.radius, omega=ref.omega,
                        heading_offset=0.0 if ref.reference == "circle" else math.pi / 2,
                        k1=ctl.k1, k2=ctl.k2, kv=ctl.kv, paper_gain=cfg.disturbance.paper_gain,
                        nu_max=cfg.nu_max, err_max=cfg.err_max)


def _numpy_plant(npr, scen_plant):
    return npr.Model(*(np.asarray(getattr(scen_plant, f)) for f in ("mass", "damp_lin", "damp_quad")))


def bench_jax(n: int, steps: int, repeats: int, key, mesh=None) -> tuple[dict, tuple]:
    """env-steps/s of the jitted, vmapped rollout with reduced (per-rollout) metrics, on one device or split over
    `mesh`; also returns the outputs (to compare a split batch with one device)."""
    run = rollout.make_rollout(sim_config(steps), n, mesh=mesh)
    t = time.perf_counter()
    outputs = jax.block_until_ready(run(key))  # warm-up: compile (or load from a persistent cache) plus one run
    first_call_s = time.perf_counter() - t
    best, times = best_of(lambda: jax.block_until_ready(run(key)), repeats)
    row = {"num_rollouts": n, "steps": steps, "devices": 1 if mesh is None else mesh.size,
           "env_steps": n * steps, "first_call_s": first_call_s, "best_s": best, "times_s": times,
           "env_steps_per_s": n * steps / best}
    return row, jax.device_get(outputs[:2])


def _max_rel_diff(a, b) -> float:
    """max |a - b| / |a| over the finite entries of two arrays (0 where a = 0 = b)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    if not ok.any():
        return 0.0
    return float(np.max(np.abs(a[ok] - b[ok]) / np.maximum(np.abs(a[ok]), np.finfo(np.float32).tiny)))


def bench_numpy(npr, n: int, steps: int, repeats: int, seed: int) -> dict:
    """env-steps/s of the NumPy per-step loop on N randomised plants (the same model-error law as JAX's)."""
    cfg = sim_config(steps)
    plant = npr.random_plants(np.random.default_rng(seed), n, cfg.plant.eps_mass, cfg.plant.eps_damp)
    settings = _numpy_settings(npr, cfg)
    best, times = best_of(lambda: npr.simulate(plant, steps, settings), repeats)
    return {"num_rollouts": n, "steps": steps, "env_steps": n * steps, "best_s": best, "times_s": times,
            "env_steps_per_s": n * steps / best}


def check_agreement(npr, steps: int, key) -> dict:
    """Max |NumPy - JAX| over one rollout's eta and nu trajectory (same plant draw, same start, float32 both)."""
    cfg = sim_config(steps)
    run = rollout.make_rollout(cfg, 1, trajectory=True)
    # one compiled program returns the rollout and the very plant it drew
    per, diverged, trace, plant = jax.device_get(
        jax.jit(lambda k: (*run(k), rollout.draw_batch(k, cfg, 1)[0].plant))(key))
    ref = npr.simulate(_numpy_plant(npr, plant), steps, _numpy_settings(npr, cfg), record=True)
    d_eta = np.abs(ref["eta"] - np.asarray(trace.eta))
    return {"steps": steps, "max_abs_diff_eta": float(d_eta.max()),
            "max_abs_diff_eta_per_axis": [float(v) for v in d_eta.max(axis=(0, 2))],
            "max_abs_diff_nu": float(np.abs(ref["nu"] - np.asarray(trace.nu)).max()),
            "max_rel_diff_mse": float(np.max(np.abs(ref["mse"] - per["mse"]) / np.abs(per["mse"]))),
            "diverged_jax": bool(diverged[0]), "diverged_numpy": bool(ref["diverged"][0])}


def format_sim_table(report: dict) -> str:
    """N | JAX env-steps/s on 1 and K devices | NumPy env-steps/s | JAX/NumPy for both."""
    k = report["plan"]["devices"]
    rows = {name: {r["num_rollouts"]: r for r in report[name]} for name in ("jax", "jax_devices", "numpy")}
    rate = lambda r, w: f"{r['env_steps_per_s']:>{w}.4g}" if r else f"{'-':>{w}}"
    ratio = lambda name, n: f"{report[name][str(n)]:>11.1f}" if str(n) in report[name] else f"{'-':>11}"
    head = (f"{'N':>7} | {'JAX 1 device':>13} | {f'JAX {k} devices':>14} | {'NumPy':>10} | {'JAX/NumPy':>11} | "
            f"{f'{k} dev/NumPy':>11} | {'JAX 1st call s':>14}")
    lines = ["env-steps/s", head, "-" * len(head)]
    for n in sorted(set().union(*rows.values())):
        j, jd, p = (rows[name].get(n) for name in ("jax", "jax_devices", "numpy"))
        comp = f"{j['first_call_s']:>14.2f}" if j else f"{'-':>14}"
        lines.append(f"{n:>7} | {rate(j, 13)} | {rate(jd, 14)} | {rate(p, 10)} | {ratio('ratio', n)} | "
                     f"{ratio('ratio_devices', n)} | {comp}")
    return "\n".join(lines)


def add_sim_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of `bench sim`."""
    p.add_argument("--quick", action="store_true", help="tiny sizes: a smoke test, not a measurement")
    p.add_argument("--out", default="runs/bench/sim.json",
                   help="JSON report, checked writable before any work [default: runs/bench/sim.json]")
    p.add_argument("--jax-n", type=_int_list("jax-n"), default=None, metavar="N,N,...",
                   help=f"JAX batch sizes (1 to {MAX_BATCH}) [default: {','.join(map(str, SIM_FULL['jax_n']))}]")
    p.add_argument("--numpy-n", type=_int_list("numpy-n"), default=None, metavar="N,N,...",
                   help=f"NumPy batch sizes (1 to {MAX_BATCH}) [default: {','.join(map(str, SIM_FULL['numpy_n']))}]")
    p.add_argument("--steps", type=cli.bounded(int, 1, MAX_STEPS), default=None,
                   help=f"JAX steps per rollout (1 to {MAX_STEPS}) [default: {SIM_FULL['jax_steps']}]")
    p.add_argument("--numpy-steps", type=cli.bounded(int, 1, MAX_STEPS), default=None,
                   help=f"NumPy steps per rollout (1 to {MAX_STEPS}) [default: {SIM_FULL['numpy_steps']}]")
    p.add_argument("--repeats", type=cli.bounded(int, 1), default=None, help="timed runs, best kept [default: 3]")
    p.add_argument("--seed", type=cli.bounded(int, 0, 2**31 - 1), default=0)
    cli.add_devices_flag(p, what="every --jax-n above 1 (N = 1 runs on one device only)")


def run_sim(args: argparse.Namespace) -> int:
    """`bench sim`: JAX against NumPy simulation throughput over batch sizes (and devices); writes the report."""
    prog = "python -m auvjax.bench sim"
    plan = dict(SIM_QUICK if args.quick else SIM_FULL)
    for name, value in (("jax_n", args.jax_n), ("numpy_n", args.numpy_n), ("jax_steps", args.steps),
                        ("numpy_steps", args.numpy_steps), ("repeats", args.repeats)):
        if value is not None:
            plan[name] = value
    # the same rule as `python -m auvjax.rollout`: an explicit --devices must divide every split batch, the default
    # is the host's cores reduced to the largest count that divides them all; before the first JAX operation
    split = [n for n in plan["jax_n"] if n > 1]
    plan["devices"] = cli.split_devices(prog, args.devices, {"--jax-n above 1": split})
    mesh = None if plan["devices"] == 1 else sharding.batch_mesh(plan["devices"])
    out = cli.output_file(prog, "--out", args.out)
    load_at_start = load_average()
    npr = load_numpy_reference()
    key = jax.random.key(args.seed)
    cfg = sim_config(plan["jax_steps"])
    try:  # the largest batch, before any allocation
        rollout.check_memory(cfg, max(plan["jax_n"]), "--jax-n")
    except cli.UsageError as err:
        cli.fail(prog, str(err))
    print(f"sim benchmark on {jax.default_backend()} ({jax.devices()[0]}); paper case: disturbance "
          f"{cfg.disturbance.disturbance}, start {cfg.start}, dt {cfg.dt}, {cfg.dtype}, eps_mass "
          f"{cfg.plant.eps_mass}, eps_damp {cfg.plant.eps_damp}; best of {plan['repeats']}; "
          f"{os.cpu_count()} CPUs, split over {plan['devices']} devices; load average {load_at_start}", flush=True)

    agreement = check_agreement(npr, plan["check_steps"], key)
    print(f"NumPy vs JAX, one rollout over {agreement['steps']} steps: max |d eta| = "
          f"{agreement['max_abs_diff_eta']:.3g}, max |d nu| = {agreement['max_abs_diff_nu']:.3g}, "
          f"max rel d mse = {agreement['max_rel_diff_mse']:.3g}", flush=True)

    jax_rows, split_rows, numpy_rows = [], [], []
    for n in plan["jax_n"]:
        row, one = bench_jax(n, plan["jax_steps"], plan["repeats"], key)
        jax_rows.append(row)
        print(f"  jax   N={n:>6}, 1 device: {row['env_steps_per_s']:.4g} env-steps/s", flush=True)
        if mesh is not None and n > 1:
            row, split = bench_jax(n, plan["jax_steps"], plan["repeats"], key, mesh)
            pairs = list(zip(jax.tree.leaves(one), jax.tree.leaves(split)))
            row["same_as_one_device"] = all(bool(np.array_equal(a, b, equal_nan=True)) for a, b in pairs)
            row["max_rel_diff_to_one_device"] = max(_max_rel_diff(a, b) for a, b in pairs)
            split_rows.append(row)
            print(f"  jax   N={n:>6}, {mesh.size} devices: {row['env_steps_per_s']:.4g} env-steps/s "
                  f"(same bits as 1 device: {row['same_as_one_device']}, max rel diff "
                  f"{row['max_rel_diff_to_one_device']:.1e})", flush=True)
    for n in plan["numpy_n"]:
        numpy_rows.append(bench_numpy(npr, n, plan["numpy_steps"], plan["repeats"], args.seed))
        print(f"  numpy N={n:>6}: {numpy_rows[-1]['env_steps_per_s']:.4g} env-steps/s", flush=True)
    np_rate = {r["num_rollouts"]: r["env_steps_per_s"] for r in numpy_rows}
    ratios = lambda rows: {str(r["num_rollouts"]): r["env_steps_per_s"] / np_rate[r["num_rollouts"]]
                           for r in rows if r["num_rollouts"] in np_rate}

    report = {"benchmark": "sim", "quick": bool(args.quick), "seed": args.seed, "plan": plan,
              "environment": environment(load_at_start), "config": config_to_dict(cfg),
              "metric": "env-steps/s = rollouts x steps / best wall seconds (after a warm-up compile)",
              "jax": jax_rows, "jax_devices": split_rows, "numpy": numpy_rows, "ratio": ratios(jax_rows),
              "ratio_devices": ratios(split_rows), "agreement": agreement}
    report["config"]["horizon"] = "steps x dt (per row)"
    with cli.writing(prog, "--out", out):
        write_json(out, report)
    print(format_sim_table(report))
    print(f"wrote {out}")
    return 0

