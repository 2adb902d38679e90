"""Benchmarks: `python -m auvjax.bench {sim,train} [--quick] [--out FILE] [flags]`.

`sim` measures closed-loop env-steps/s (rollouts x steps / wall seconds, best of several runs after a warm-up
compile) of `rollout.make_rollout` on the paper case (paper disturbance, start on the reference, dt 0.1, float32,
reduced metrics) at several batch sizes N, on one device and with the batch split over `--devices` devices (on a
CPU: the host split into one device per core, the default), and of the plain NumPy loop in
`experiments/numpy_reference.py` on the same closed loop; it checks that one NumPy and one JAX trajectory agree and
compares the split batch's metrics with one device's (same bits, max relative difference), and writes a JSON report.

`train` measures the default trainer (the seconds to build its init and chunk as the CLI does, and whether they
were compiled or loaded whole from the executable cache; env-steps/s, updates/s), TD3 updates/s and achieved
GFLOP/s at 256x256 networks and batch 256 against a plain matmul chain of the critic's shapes, and the time to quality
per seed (`--seeds`, default 100,101,102): training wall seconds (compile included, evaluation excluded) until,
on the seed's validation stream, the paired steady-window reduction of means beats the paper's on every axis and
LRL loses no more rollouts (diverged or heading_lost) than L; the seed's test stream, evaluated once at that chunk,
gives the reported reductions and outcomes (`auvjax.streams`: the stop never sees the test stream). The time to
quality runs twice, each time in a fresh process (`bench ttq`) sharing one temporary compilation cache: per seed,
`cold_s` is the training wall time at the stop with the cache empty, `warm_s` with it filled by the first run
(`reached_s`, None when never reached, is the cold run's). `--ttq-out PATH` writes
that part alone as strict JSON (seeds, stop_stream, report_stream, criterion, per_seed, summary, eval_rollouts,
environment, command).

`ttq` is the time to quality alone, in its own process, with the compilation cache `--compile-cache` names.

Every `--out` is checked writable before any work (one line naming the flag and exit 2 otherwise); every report is
strict JSON written atomically (`auvjax.files`). Every subcommand takes `--compile-cache DIR|off`
(`cli.use_compile_cache`).

Subcommands are registered in `COMMANDS` (name -> Command(help, add_arguments, run)); add one there.
"""
from __future__ import annotations

import argparse
import importlib.util
import math
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import cli, config, files
from auvjax import closed_loop as cl
from auvjax import rollout, sharding
from auvjax.config import config_to_dict
from auvjax.metrics import AXES
from auvjax.train import percent

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Command:
    """One subcommand: its help line, a function adding its flags to a subparser, and `run(args) -> exit code`."""

    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


# --- helpers shared by subcommands ------------------------------------------------------------------------------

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


def load_average() -> float | None:
    """The 1-minute load average (other work on the machine skews every timing)."""
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else None


def cpu_model() -> str | None:
    """The CPU's model name (from /proc/cpuinfo on Linux, else `platform.processor()`; None when unknown)."""
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def environment(load_at_start: float | None = None) -> dict:
    """What the numbers were measured on."""
    dev = jax.devices()[0]
    return {"backend": jax.default_backend(), "device": str(getattr(dev, "device_kind", dev)),
            "cpu_model": cpu_model(), "cpu_count": os.cpu_count(), "machine": platform.machine(),
            "python": platform.python_version(),
            "jax": jax.__version__, "numpy": np.__version__,
            "load_avg_1min_start": load_at_start, "load_avg_1min_end": load_average()}


def write_json(path, obj) -> Path:
    """Write `obj` as strict JSON (non-finite numbers as null) to `path` atomically, creating its folder."""
    return files.write_json(files.ensure_file_parent(path), obj)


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


# --- sim --------------------------------------------------------------------------------------------------------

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
        files.write_json(out, report)
    print(format_sim_table(report))
    print(f"wrote {out}")
    return 0


# --- train --------------------------------------------------------------------------------------------------------

PAPER_REDUCTION = {"x": 0.55, "y": 0.71, "psi": 0.67}
TTQ_SEEDS = (100, 101, 102)  # default time-to-quality seeds
MIN_SEEDS, MAX_SEEDS = 3, 64


def _timed(fn, *args):
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - start


def _update_program(td3_cfg, obs_dim: int, num_updates: int):
    """A jitted scan of `num_updates` TD3 updates on a filled random buffer, and one update alone (for FLOPs)."""
    from auvjax.buffer import buffer_add, buffer_init, buffer_sample
    from auvjax.td3 import td3_init, td3_update

    def fill(key):
        n = 4096
        k1, k2, k3 = jax.random.split(key, 3)
        buf = buffer_init(n, obs_dim, 3)
        obs = jax.random.normal(k1, (n, obs_dim))
        act = jax.random.uniform(k2, (n, 3), minval=-1, maxval=1)
        return buffer_add(buf, obs, act, -jnp.sum(obs**2, -1), jnp.roll(obs, 1, 0), jnp.zeros(n),
                          None), td3_init(k3, td3_cfg, obs_dim, 3)

    def many(agent, buf, key):
        def one(agent, k):
            ks, ku = jax.random.split(k)
            agent, m = td3_update(agent, buffer_sample(buf, ks, td3_cfg.batch_size), ku, td3_cfg)
            return agent, m["critic_loss"]
        return jax.lax.scan(one, agent, jax.random.split(key, num_updates))

    def single(agent, buf, key):
        return td3_update(agent, buffer_sample(buf, key, td3_cfg.batch_size), key, td3_cfg)

    return jax.jit(fill), jax.jit(many), jax.jit(single)


def update_matmul_flops(td3_cfg, obs_dim: int, act_dim: int) -> float:
    """Matmul FLOPs of one TD3 update, averaged over the policy delay (backward passes counted as 2x forward).

    Critic step: target actor and twin target critics forward, twin critics forward and backward.
    Actor step (every `policy_delay`): actor forward and backward, Q1 forward and its input gradient.
    """
    def macs(widths):
        return sum(a * b for a, b in zip(widths[:-1], widths[1:]))

    q = macs([obs_dim + act_dim, *td3_cfg.critic_hidden, 1])
    pi = macs([obs_dim, *td3_cfg.actor_hidden, act_dim])
    per_sample = pi + 2 * q + 2 * q * 3 + (3 * pi + 2 * q) / td3_cfg.policy_delay
    return 2.0 * td3_cfg.batch_size * per_sample


def _matmul_chain(batch: int, widths: list[int], repeats: int):
    """A jitted scan of plain matmul chains batch x w0 -> w1 -> ...; returns (fn, flops per call)."""
    def chain(x, ws):
        def body(x, _):
            h = x
            for w in ws:
                h = jnp.maximum(h @ w, 0.0)
            return x + 1e-3 * h.sum(), None
        return jax.lax.scan(body, x, None, length=repeats)[0]

    flops = 2 * batch * sum(a * b for a, b in zip(widths[:-1], widths[1:])) * repeats
    return jax.jit(chain), flops


def bench_train(args) -> int:
    """Trainer throughput, update speed at 256x256/batch 256, achieved GFLOP/s, and time to the paper's quality."""
    from auvjax.env import obs_dim as env_obs_dim
    from auvjax.td3 import TD3Config
    from auvjax.train import preset_config
    from auvjax.trainer import compile_trainer, make_trainer

    prog = "python -m auvjax.bench train"
    out = cli.output_file(prog, "--out", args.out)
    ttq_out = None if args.ttq_out is None else cli.output_file(prog, "--ttq-out", args.ttq_out)
    report: dict = {"environment": environment(), "command": args.command_line,
                    "compile_cache": None if args.compile_cache_dir is None else str(args.compile_cache_dir)}
    cfg = quick_config() if args.quick else preset_config("paper")
    # 1. the default trainer: its init and chunk as the CLI gets them (compiled side by side, or loaded whole from
    #    the executable cache), then env-steps/s and updates/s of a chunk past the warm-up
    trainer = make_trainer(cfg)
    start = time.perf_counter()
    init, chunk, compiled = compile_trainer(trainer, jax.random.key(0), cfg)
    compile_s = time.perf_counter() - start
    state = init(jax.random.key(0), cfg)
    (state, _), first_s = _timed(chunk, state, cfg)
    (state, _), chunk_s = _timed(chunk, state, cfg)
    steps = cfg.chunk_steps
    report["default"] = {"preset": "tiny" if args.quick else "paper", "compile_s": compile_s,
                         "compiled_programs": compiled,
                         "compile_note": "compile_s: init and chunk built as the CLI builds them (compile_trainer): "
                                         "compiled side by side, or loaded whole from the executable cache (then "
                                         "compiled_programs is empty and compile_s is the load)",
                         "first_chunk_s": first_s, "chunk_s": chunk_s, "num_envs": cfg.num_envs,
                         "env_steps_per_s": steps * cfg.num_envs / chunk_s,
                         "updates_per_s": steps * cfg.updates_per_step / chunk_s,
                         "actor_hidden": list(cfg.td3.actor_hidden), "batch_size": cfg.td3.batch_size}
    # 2. updates alone at 256x256, batch 256, one agent; FLOPs from XLA's cost analysis of one update
    big = TD3Config(actor_hidden=(256, 256), critic_hidden=(256, 256), batch_size=256)
    obs_dim = env_obs_dim(cfg.env)
    n_upd = 20 if args.quick else 200
    fill, many, single = _update_program(big, obs_dim, n_upd)
    buf, agent = fill(jax.random.key(1))
    flops = single.lower(agent, buf, jax.random.key(2)).compile().cost_analysis()["flops"]
    many_c = many.lower(agent, buf, jax.random.key(2)).compile()
    jax.block_until_ready(many_c(agent, buf, jax.random.key(3)))
    upd_s = min(_timed(many_c, agent, buf, jax.random.key(4 + i))[1] for i in range(3))
    widths = [obs_dim + 3, 256, 256, 1]
    reps = 20 if args.quick else 200
    mm, mm_flops_per_call = _matmul_chain(256, widths, reps)
    x = jnp.ones((256, widths[0]))
    ws = [jax.random.normal(jax.random.key(i), (a, b)) / math.sqrt(a) for i, (a, b) in
          enumerate(zip(widths[:-1], widths[1:]))]
    jax.block_until_ready(mm(x, ws))
    mm_s = min(_timed(mm, x, ws)[1] for _ in range(3))
    mm_flops = update_matmul_flops(big, obs_dim, 3)
    report["td3_256x256_batch256"] = {
        "updates_per_s": n_upd / upd_s, "flops_per_update": mm_flops, "update_gflops": mm_flops * n_upd / upd_s / 1e9,
        "xla_cost_analysis_flops_per_update": flops,
        "matmul_chain_gflops": mm_flops_per_call / mm_s / 1e9,
        "note": "flops_per_update counts the update's matmuls (update_matmul_flops); XLA's cost analysis counts "
                "both branches of the delayed-actor lax.cond and elementwise work, so it is an upper bound; the "
                "matmul chain has the critic's layer shapes"}
    d, u = report["default"], report["td3_256x256_batch256"]
    built = (f"compiled {' and '.join(d['compiled_programs'])} in" if d["compiled_programs"]
             else "init and chunk loaded from the executable cache in")
    print(f"default ({d['preset']}): {built} {d['compile_s']:.1f} s, {d['env_steps_per_s']:.0f} env-steps/s, "
          f"{d['updates_per_s']:.0f} updates/s ({d['num_envs']} envs, {d['actor_hidden']} nets, batch "
          f"{d['batch_size']})")
    print(f"256x256 batch 256: {u['updates_per_s']:.0f} updates/s, {u['update_gflops']:.1f} GFLOP/s in the update vs "
          f"{u['matmul_chain_gflops']:.1f} GFLOP/s in a plain matmul chain "
          f"({u['update_gflops'] / u['matmul_chain_gflops']:.0%})", flush=True)
    # 3. time to quality per seed: stop on the validation stream, report the test stream; cold and warm
    n_val, n_test = ttq_rollouts(args)
    print(f"time to quality: {len(args.seeds)} seeds, {n_val} validation and {n_test} test rollouts each, twice in "
          "a fresh process (`bench ttq`): cold (empty compilation cache), then warm (the same cache)", flush=True)
    flags = ["--seeds", ",".join(map(str, args.seeds)), "--validation-rollouts", str(n_val),
             "--test-rollouts", str(n_test)] + (["--quick"] if args.quick else [])
    q = report["time_to_quality"] = cold_warm_time_to_quality(flags, prog)
    for row in q["per_seed"]:
        print(format_seed(row, n_test))
    with cli.writing(prog, "--out", out):
        files.write_json(out, report)
    print(format_summary(q))
    print(f"wrote {out}")
    if ttq_out is not None:
        with cli.writing(prog, "--ttq-out", ttq_out):
            kept = write_time_to_quality(ttq_out, time_to_quality_report(q, report["environment"], args.command_line))
        print(f"wrote {ttq_out}" + (" (its `peers` object, experiments/bench_peers.py's part, kept)" if kept else ""))
    return 0


def write_time_to_quality(path: Path | str, report: dict) -> bool:
    """Write the time-to-quality JSON, keeping the `peers` object of the file it replaces (written by
    experiments/bench_peers.py, which in turn keeps the rest); returns whether there was one to keep. An existing
    file that does not parse is replaced whole."""
    try:
        peers = files.read_json(path).get("peers") if Path(path).exists() else None
    except (files.FileFormatError, AttributeError):
        peers = None
    files.write_json(path, report if peers is None else {**report, "peers": peers})
    return peers is not None


def ttq_rollouts(args) -> tuple[int, int]:
    """The validation and test rollouts per seed of `--validation-rollouts`/`--test-rollouts` (defaults by --quick)."""
    return args.validation_rollouts or (16 if args.quick else 64), args.test_rollouts or (32 if args.quick else 256)


def run_ttq(args) -> int:
    """`bench ttq`: the time to quality alone, in this process, with the compilation cache of --compile-cache."""
    from auvjax.train import preset_config

    prog = "python -m auvjax.bench ttq"
    out = cli.output_file(prog, "--out", args.out)
    cfg = quick_config() if args.quick else preset_config("paper")
    n_val, n_test = ttq_rollouts(args)
    block = time_to_quality(cfg, args.seeds, n_val, n_test)
    with cli.writing(prog, "--out", out):
        files.write_json(out, time_to_quality_report(block, environment(), args.command_line))
    print(format_summary(block))
    print(f"wrote {out}")
    return 0


COLD_WARM = ("cold_s: train_s at the stop (reached_s when the seed reached the criterion, else after the last "
             "chunk) of a fresh process (`python -m auvjax.bench ttq`) whose compilation cache was an empty "
             "temporary folder (every program compiled); warm_s: the same of a second fresh process on that folder, "
             "filled by the first (the init and chunk programs loaded from it whole: `warm_compiled_programs`, what "
             "that run compiled, is empty); the rest of the row is the cold run's")


def cold_warm_time_to_quality(flags: list[str], prog: str, run=subprocess.run) -> dict:
    """The time-to-quality block of `bench ttq <flags>` run twice in fresh processes on one temporary compilation
    cache: first with the cache empty (cold), then with it filled by the first run (warm). The cold run's block is
    returned, each `per_seed` row with `cold_s` (its train_s at the stop: reached_s when reached, else after the
    last chunk), `warm_s` (the same of the warm run, for that seed) and `warm_chunk`, and the block with
    `warm_compile_s` and `warm_compiled_programs` (what the warm run compiled: nothing, when the executable cache
    held both programs).

    A fresh process is what measures the cache: within one process JAX's in-memory jit cache would hide it.
    `run` is `subprocess.run` (a test passes its own).
    """
    blocks = {}
    with tempfile.TemporaryDirectory(prefix="auvjax-ttq-") as tmp:
        cache = Path(tmp) / "compile-cache"
        cache.mkdir()
        for mode in ("cold", "warm"):
            path = Path(tmp) / f"{mode}.json"
            cmd = [sys.executable, "-m", "auvjax.bench", "ttq", *flags, "--compile-cache", str(cache),
                   "--out", str(path)]
            proc = run(cmd, stdout=subprocess.PIPE, text=True)
            if proc.returncode != 0:
                print(f"{prog}: error: the {mode} time-to-quality run (`{shlex.join(cmd[1:])}`) exited with "
                      f"{proc.returncode}", file=sys.stderr)
                raise SystemExit(1)
            blocks[mode] = files.read_json(path)
    cold, warm = blocks["cold"], blocks["warm"]
    warm_rows = {r["seed"]: r for r in warm["per_seed"]}
    for row in cold["per_seed"]:
        other = warm_rows[row["seed"]]
        row.update(cold_s=row["train_s"], warm_s=other["train_s"], warm_chunk=other["chunk"])
    cold.pop("environment", None)
    cold.pop("command", None)
    cold["warm_compile_s"] = warm["compile_s"]
    cold["warm_compiled_programs"] = warm["compiled_programs"]
    cold["cold_warm"] = COLD_WARM
    return cold


CRITERION = ("stop after the first chunk at which, on the seed's validation stream, the paired steady-window "
             "reduction of means 1 - mean(LRL)/mean(L) (over the scenarios that diverged under neither) beats the "
             f"paper's on every axis (x {PAPER_REDUCTION['x']}, y {PAPER_REDUCTION['y']}, psi "
             f"{PAPER_REDUCTION['psi']}) and LRL has no more diverged plus heading_lost validation rollouts than L; "
             "the seed's test stream is evaluated once, at that chunk (after the last chunk when never reached), "
             "and only reported")


def beats_paper(paired: dict, base: dict, learned: dict) -> bool:
    """The stop rule (CRITERION) on one comparison's `paired` block and the L and LRL summaries (`outcomes`)."""
    red = paired["steady"]["reduction_of_means"]
    better = all(red[a] is not None and red[a] > PAPER_REDUCTION[a] for a in PAPER_REDUCTION)
    lost = lambda summary: summary["outcomes"]["diverged"] + summary["outcomes"]["heading_lost"]
    return better and lost(learned) <= lost(base)


def quick_config():
    """The `--quick` training config: the tiny preset, 4 chunks, the steady window from 1 s of its 2 s rollouts."""
    from auvjax.train import preset_config

    cfg = preset_config("tiny").replace(episodes=4, num_chunks=4)
    return config.apply_updates(cfg, {("env", "sim", "steady_t0"): 1.0})


def time_to_quality(cfg, seeds: list[int], n_validation: int, n_test: int) -> dict:
    """Per seed, the training wall seconds until the stop rule holds on validation, and the test stream's numbers.

    Each seed trains from `stream_key(seed, "train")` chunk by chunk; after every chunk L and LRL run on
    `n_validation` scenarios of the seed's validation stream, and training stops at the first chunk where
    `beats_paper` holds: the paired steady-window reduction of means beats PAPER_REDUCTION on every axis and LRL has
    no more diverged plus heading_lost rollouts than L. Only then (or after the last chunk) do L and LRL run once
    on `n_test` scenarios of the seed's test stream; the test numbers are reported, never looked at to stop.
    The clock counts init and chunks plus the one-off compile of both (measured once, charged to every seed);
    evaluation is timed apart and excluded. The evaluation programs take the actor parameters as an argument and
    are compiled once for all chunks and seeds.
    """
    from auvjax.evaluation import comparison, eval_sim, learned_rollout
    from auvjax.rollout import make_rollout
    from auvjax.streams import stream_key
    from auvjax.trainer import compile_trainer, make_trainer

    sim = eval_sim(cfg.env, cfg.eval_horizon)
    programs = {stream: (make_rollout(sim, n), learned_rollout(cfg.env, cfg.td3, sim, n))
                for stream, n in (("validation", n_validation), ("test", n_test))}
    trainer = make_trainer(cfg)
    start = time.perf_counter()
    key = stream_key(seeds[0], "train")
    init, chunk, compiled = compile_trainer(trainer, key, cfg)
    compile_s = time.perf_counter() - start

    def seed_run(seed: int) -> dict:
        t = time.perf_counter()
        base = {s: jax.device_get(run(stream_key(seed, s))[:2]) for s, (run, _) in programs.items()}
        versus = lambda s, params: comparison(base[s], jax.device_get(programs[s][1](stream_key(seed, s), params)[:2]))
        eval_s = time.perf_counter() - t  # L's runs, before the training clock starts
        train_start, loop_eval_s = time.perf_counter(), 0.0
        state, history = init(stream_key(seed, "train"), cfg), []
        for i in range(cfg.num_chunks):
            state = jax.block_until_ready(chunk(state, cfg)[0])
            train_s = compile_s + time.perf_counter() - train_start - loop_eval_s
            t = time.perf_counter()
            val = versus("validation", state.agent.actor_params)
            passed = beats_paper(val["paired"], val["L"], val["LRL"])
            loop_eval_s += time.perf_counter() - t
            history.append({"chunk": i, "vector_steps": int(state.step), "train_s": train_s,
                            "reduction_of_means": val["paired"]["steady"]["reduction_of_means"],
                            "outcomes": {c: val[c]["outcomes"] for c in ("L", "LRL")}, "passed": passed})
            if passed:
                break
        t = time.perf_counter()
        test = versus("test", state.agent.actor_params)
        eval_s += loop_eval_s + time.perf_counter() - t
        steady = test["paired"]["steady"]
        return {"seed": seed, "reached_s": train_s if passed else None, "train_s": train_s, "chunk": i,
                "vector_steps": int(state.step), "eval_s": eval_s, "test_reduction": steady["reduction_of_means"],
                "test_reduction_median": steady["reduction_median"],
                "test_paired": {"n": test["paired"]["n"], "excluded": test["paired"]["excluded"]},
                "test_outcomes": {c: test[c]["outcomes"] for c in ("L", "LRL")}, "validation_history": history}

    per_seed = []
    for seed in seeds:
        per_seed.append(seed_run(seed))
        print(format_seed(per_seed[-1], n_test), flush=True)
    reached = [r["reached_s"] for r in per_seed if r["reached_s"] is not None]
    median = float(np.median(reached + [math.inf] * (len(seeds) - len(reached))))
    block = {"seeds": list(seeds), "stop_stream": "validation", "report_stream": "test", "criterion": CRITERION,
             "paper_reduction": PAPER_REDUCTION, "eval_rollouts": {"validation": n_validation, "test": n_test},
             "eval_horizon_s": cfg.eval_horizon, "steady_t0_s": cfg.env.sim.steady_t0, "compile_s": compile_s,
             "compiled_programs": compiled,
             "clock": "train_s: wall seconds of init and chunks plus the one-off compile of both (measured once, "
                      "charged to every seed); evaluation timed apart (eval_s) and excluded",
             "per_seed": per_seed,
             "summary": {"median_reached_s": median if math.isfinite(median) else None,
                         "seeds_reached": len(reached), "seeds": len(seeds),
                         "median_test_reduction": {a: float(np.median([_or_nan(r["test_reduction"][a])
                                                                       for r in per_seed])) for a in AXES},
                         "note": "median_reached_s is over all seeds, a seed that never reached counting as "
                                 "infinitely late (null when half or more never reached); median_test_reduction "
                                 "is the median over seeds of test_reduction"}}
    return files.finite_json(block)


def _or_nan(value) -> float:
    return math.nan if value is None else float(value)


def format_seed(row: dict, n_test: int) -> str:
    """One line: when the seed reached the stop rule and its test reductions and outcomes."""
    when = (f"reached in {row['reached_s']:.1f} s" if row["reached_s"] is not None
            else f"not reached ({row['train_s']:.1f} s)")
    red = "  ".join(f"{a} {percent(row['test_reduction'][a])} / {percent(row['test_reduction_median'][a])}"
                    for a in AXES)
    lost = {c: o["diverged"] + o["heading_lost"] for c, o in row["test_outcomes"].items()}
    cold_warm = f" (cold {row['cold_s']:.1f} s, warm {row['warm_s']:.1f} s)" if "cold_s" in row else ""
    return (f"  seed {row['seed']}: {when}{cold_warm} at chunk {row['chunk']} ({row['vector_steps']} vector "
            f"steps); test ({n_test} rollouts) steady reduction of means / median: {red}; diverged + heading_lost "
            f"L {lost['L']}, LRL {lost['LRL']}")


def format_summary(block: dict) -> str:
    """One line: the median time to quality over seeds and how many reached it."""
    s = block["summary"]
    median = "not reached" if s["median_reached_s"] is None else f"{s['median_reached_s']:.1f} s"
    return (f"time to the paper's reductions (stop on validation, report on test; train wall incl. compile, eval "
            f"excluded): median {median} over {s['seeds']} seeds, {s['seeds_reached']} of {s['seeds']} reached; "
            f"median test reduction of means " + "  ".join(f"{a} {percent(s['median_test_reduction'][a])}"
                                                             for a in AXES))


def time_to_quality_report(block: dict, env: dict, command: str) -> dict:
    """The standalone time-to-quality JSON: the block, the machine and the command line (non-finite -> None)."""
    return files.finite_json({**block, "environment": env, "command": command})


def _seed_list(text: str) -> list[int]:
    seeds = [cli.bounded(int, 0, 2**31 - 1)(p.strip()) for p in text.split(",") if p.strip()]
    if not MIN_SEEDS <= len(seeds) <= MAX_SEEDS or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"expected {MIN_SEEDS} to {MAX_SEEDS} distinct comma-separated seeds, "
                                         f"got {text!r}")
    return seeds


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of `bench train`."""
    parser.add_argument("--out", default="runs/bench/train.json",
                        help="JSON report, checked writable before any work [default: runs/bench/train.json]")
    _add_ttq_arguments(parser)
    parser.add_argument("--ttq-out", default=None, metavar="PATH",
                        help="also write the time-to-quality results alone, as strict JSON, to PATH (checked "
                             "writable before any work)")


def add_ttq_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of `bench ttq`."""
    parser.add_argument("--out", default="runs/bench/ttq.json",
                        help="strict-JSON time-to-quality report, checked writable before any work "
                             "[default: runs/bench/ttq.json]")
    _add_ttq_arguments(parser)


def _add_ttq_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help="tiny sizes, for a smoke test")
    parser.add_argument("--seeds", type=_seed_list, default=list(TTQ_SEEDS), metavar="S,S,S",
                        help=f"time-to-quality seeds: {MIN_SEEDS} to {MAX_SEEDS} distinct integers 0 to 2147483647, "
                             f"each with its own train, validation and test streams "
                             f"[default: {','.join(map(str, TTQ_SEEDS))}]")
    parser.add_argument("--validation-rollouts", type=cli.bounded(int, 1, 1 << 20), default=None, metavar="N",
                        help="validation scenarios per seed, evaluated after every chunk to decide when to stop "
                             "(1 to 1048576) [default: 64; --quick: 16]")
    parser.add_argument("--test-rollouts", type=cli.bounded(int, 1, 1 << 20), default=None, metavar="N",
                        help="test scenarios per seed, evaluated once at the stop and only reported (1 to 1048576) "
                             "[default: 256; --quick: 32]")


COMMANDS: dict[str, Command] = {
    "sim": Command("closed-loop env-steps/s: JAX make_rollout vs a NumPy per-step loop", add_sim_arguments, run_sim),
    "train": Command("trainer env-steps/s and updates/s, TD3 256x256 updates/s and GFLOP/s, and per seed the time "
                     "to the paper's reductions (stop on the validation stream, report the test stream)",
                     add_train_arguments, bench_train),
    "ttq": Command("the time to the paper's reductions alone, in this process, with the compilation cache of "
                   "--compile-cache (`train` runs it twice in fresh processes: cold and warm)", add_ttq_arguments,
                   run_ttq),
}


def main(argv=None) -> int:
    """CLI entry point: dispatch to the named subcommand."""
    parser = cli.ArgumentParser(prog="python -m auvjax.bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, command in COMMANDS.items():
        subparser = sub.add_parser(name, help=command.help, description=command.help)
        command.add_arguments(subparser)
        cli.add_compile_cache_flag(subparser)
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    args.command_line = shlex.join(["python", "-m", "auvjax.bench", *argv])
    args.compile_cache_dir = cli.use_compile_cache(args.compile_cache, f"{parser.prog} {args.command}")
    return COMMANDS[args.command].run(args)


if __name__ == "__main__":
    raise SystemExit(main())
