"""Sweep throughput: per-member wall time of a population in ONE vmapped program vs the members one after another.

    python experiments/bench_sweep.py [--sizes 1,4,16,64] [--episodes 50] [--repeats 3] [--devices 4]
                                      [--out runs/bench/sweep.json]

Config: the `tiny` preset (4 environments, 16x16 networks, batch 16) with --episodes episodes (10 vector steps
each), members differing in actor_lr (log-spaced 1e-3..1e-2) and seed. For each population size M:

* population: `auvjax.sweep.Program` (init + every chunk, jitted, vmapped over members, sharded over the mesh);
  the first call includes compilation, the timed call is a second run of the compiled program;
* sequential: the plain trainer (`jit(init)`, `jit(chunk)`, compiled once) run for the M members in turn.

Both are training only (no held-out evaluation). Then the population is timed again in a subprocess with
XLA_FLAGS=--xla_force_host_platform_device_count=--devices (the population sharded over that many CPU devices)
against the 1-device numbers. Writes JSON to --out and prints a table.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _ints(text):
    return [int(v) for v in text.split(",") if v.strip()]


def members_for(size, episodes):
    """M members of the tiny preset with more episodes: actor_lr log-spaced, seeds 0..M-1."""
    import numpy as np

    from auvjax import sweep
    from auvjax.train import preset_config

    base = preset_config("tiny").replace(episodes=episodes)
    lrs = np.geomspace(1e-3, 1e-2, size) if size > 1 else [5e-3]
    return [sweep.Member(i, i, 0, i, {"actor_lr": float(lr)}, base.replace(td3=base.td3.replace(actor_lr=float(lr))))
            for i, lr in enumerate(lrs)]


def time_population(size, episodes, repeats):
    """(first call incl. compile [s], best of `repeats` warm runs [s]) for one program of `size` members."""
    import jax

    from auvjax import sharding, sweep

    members = members_for(size, episodes)
    mesh = sharding.population_mesh()
    t = time.perf_counter()
    program = sweep.Program(members[0].cfg, mesh)
    padded = sharding.padded_size(size, mesh)

    def run():
        state, _, _, _ = sweep.train_population(program, members, padded)
        jax.block_until_ready(state)

    run()
    first = time.perf_counter() - t
    warm = []
    for _ in range(repeats):
        t = time.perf_counter()
        run()
        warm.append(time.perf_counter() - t)
    return {"members": size, "padded": padded, "devices": mesh.size, "first_s": first, "run_s": min(warm),
            "runs_s": warm, "per_member_s": min(warm) / size}


_SEQUENTIAL: dict = {}


def time_sequential(size, episodes, repeats):
    """The same members one after another with the plain trainer (compiled once; first_s: member 0's first call)."""
    import jax

    from auvjax.trainer import make_trainer

    members = members_for(size, episodes)
    cfg = members[0].cfg
    if cfg not in _SEQUENTIAL:  # one compilation for every size (same static config)
        tr = make_trainer(cfg)
        _SEQUENTIAL[cfg] = (jax.jit(tr.init), jax.jit(tr.chunk, donate_argnums=0))
    init, chunk = _SEQUENTIAL[cfg]

    def one(m):
        state = init(jax.random.key(m.seed), m.cfg)
        for _ in range(m.cfg.num_chunks):
            state, metrics = chunk(state, m.cfg)
        jax.block_until_ready((state, metrics))

    t = time.perf_counter()
    one(members[0])
    first = time.perf_counter() - t
    warm = []
    for _ in range(repeats):
        t = time.perf_counter()
        for m in members:
            one(m)
        warm.append(time.perf_counter() - t)
    return {"members": size, "first_s": first, "run_s": min(warm), "runs_s": warm, "per_member_s": min(warm) / size}


def worker(args) -> int:
    """Population timings only, as JSON on stdout (run under a forced device count)."""
    import jax

    rows = [time_population(n, args.episodes, args.repeats) for n in args.sizes]
    print(json.dumps({"devices": jax.device_count(), "population": rows}))
    return 0


def main(argv=None) -> int:
    """Measure population training at each size, write the report and print the table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=_ints, default=[1, 4, 16, 64], help="population sizes [default: 1,4,16,64]")
    p.add_argument("--episodes", type=int, default=50, help="training episodes per member [default: 50]")
    p.add_argument("--repeats", type=int, default=3, help="warm runs per measurement (best taken) [default: 3]")
    p.add_argument("--devices", type=int, default=4, help="forced CPU device count of the sharded run [default: 4]")
    p.add_argument("--out", default=str(ROOT / "runs" / "bench" / "sweep.json"))
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        return worker(args)

    import jax

    from auvjax.train import preset_config

    load0 = os.getloadavg()[0]
    print(f"1 device ({jax.devices()[0].platform}), sizes {args.sizes}, {args.episodes} episodes", file=sys.stderr)
    population, sequential = [], []
    for n in args.sizes:
        population.append(time_population(n, args.episodes, args.repeats))
        print(f"population {n}: {population[-1]}", file=sys.stderr)
        sequential.append(time_sequential(n, args.episodes, args.repeats))
        print(f"sequential {n}: {sequential[-1]}", file=sys.stderr)
    sharded_sizes = [n for n in args.sizes if n >= args.devices] or [args.devices]
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={args.devices}",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, __file__, "--worker", "--sizes", ",".join(map(str, sharded_sizes)), "--episodes",
           str(args.episodes), "--repeats", str(args.repeats)]
    print(f"sharded: {' '.join(cmd[1:])} with {env['XLA_FLAGS']}", file=sys.stderr)
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=3600)
    if done.returncode != 0:
        print(done.stderr, file=sys.stderr)
        return 1
    sharded = json.loads(done.stdout.strip().splitlines()[-1])
    cfg = preset_config("tiny").replace(episodes=args.episodes)
    report = {
        "benchmark": "sweep", "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "config": {"preset": "tiny", "episodes": args.episodes, "num_envs": cfg.num_envs,
                   "vector_steps": cfg.total_steps, "updates_per_member": cfg.total_steps - cfg.warmup_steps,
                   "hidden": list(cfg.td3.actor_hidden), "batch_size": cfg.td3.batch_size,
                   "swept": "actor_lr log-spaced 1e-3..1e-2, seeds 0..M-1"},
        "environment": {"backend": jax.default_backend(), "cpu_count": os.cpu_count(), "machine": platform.machine(),
                        "jax": jax.__version__, "load_avg_1min_start": load0, "load_avg_1min_end": os.getloadavg()[0],
                        "compilation_cache": os.environ.get("JAX_COMPILATION_CACHE_DIR")},
        "population_1_device": population, "sequential": sequential,
        "population_sharded": sharded["population"], "sharded_devices": sharded["devices"],
        "notes": "run_s: best warm run of the compiled program(s), training only; first_s includes compilation "
                 "(tracing + XLA) and one run (sequential: compiled once, at the first size); "
                 "per_member_s = run_s / members.",
    }
    from auvjax import files, report as reports

    out = files.ensure_file_parent(args.out)
    reports.write(out, report)
    print(format_table(report))
    print(f"wrote {out}")
    return 0


def format_table(report) -> str:
    """Per-member seconds: population (1 device), sequential, speed-up, and the sharded population."""
    sharded = {r["members"]: r for r in report["population_sharded"]}
    d = report["sharded_devices"]
    lines = [f"{'members':>7} {'pop/member s':>12} {'seq/member s':>12} {'speed-up':>8} {'pop compile+run s':>17} "
             f"{f'{d}-dev/member s':>15} {f'{d}-dev vs 1':>10}"]
    for pop, seq in zip(report["population_1_device"], report["sequential"]):
        n = pop["members"]
        sh = sharded.get(n)
        lines.append(f"{n:>7} {pop['per_member_s']:>12.4f} {seq['per_member_s']:>12.4f} "
                     f"{seq['per_member_s'] / pop['per_member_s']:>7.1f}x {pop['first_s']:>17.1f} "
                     + (f"{sh['per_member_s']:>15.4f} {pop['per_member_s'] / sh['per_member_s']:>9.2f}x" if sh
                        else f"{'-':>15} {'-':>10}"))
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
