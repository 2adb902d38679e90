"""bench_peers' many-runs mode (`--many N[,N...]`): trained policies at the paper's quality per hour.

For each N, auvjax trains N seeds of the `paper` preset as ONE program, `python -m auvjax.sweep --preset paper
--seeds S1,...,SN` in a fresh process (the seeds are the sweep's vmapped population axis, sharded over one CPU
device per core, compilation cache off), and sbx trains the same N seeds the fastest way a user would on the same
machine: as many worker processes side by side as there are cores (`os.cpu_count()`), each pinned to its share of
the cores (`taskset --cpu-list`) with its thread pools sized to that share (OMP/MKL/OpenBLAS thread counts, and
XLA's Eigen pool off at one thread: `worker_env`), the seeds dealt round-robin, each worker training its seeds one
after the other in one process (sbx's jitted programs compiled once per process, compilation cache off), one
`learn` of the preset's whole budget per seed. `wall_s` is the wall clock from the first process started to the
last policy written (process start-up and every compile included); auvjax's includes the sweep's own
validation-stream ranking of its members and its winner's test evaluation (part of the command), sbx's no
evaluation. Then, outside the clock and alike for both libraries (bench_peers' `Evaluator`), every final policy runs
on its seed's TEST stream beside L and the oracle, and counts as `reached` when `bench.beats_paper` holds there
(the paired steady-window reduction of means beats the paper's on x, y and psi, and LRL loses no more rollouts than
L). `policies_per_hour` = reached / wall_s * 3600, `trained_per_hour` = N / wall_s * 3600.
"""
from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/, also when run as a worker

from peers.report import rate_over_oracle  # noqa: E402

from auvjax import bench  # noqa: E402

ACTORS = Path("runs/bench_peers_many")  # every final actor, ACTORS/LIB-nN/SEED.msgpack (for peer_front's defaults)
FIRST_SEED = 1000  # fresh seeds, never used before: N seeds from here (1000-1007 for N = 8, 1000-1031 for N = 32)
LIBRARIES = ("auvjax", "sbx")
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
CLOCK = ("wall_s: from the first process started to the last of the N policies written, process start-up and "
         "every compile included (compilation cache off); auvjax's includes the sweep's own validation ranking and "
         "its winner's test evaluation, sbx's no evaluation; the test evaluation that counts `reached` runs after "
         "the clock, alike for both")
CRITERION = ("reached: bench.beats_paper on the final policy's test-stream comparison (its seed's test stream, "
             "L beside LRL on the same scenarios): the paired steady-window reduction of means beats the paper's on "
             "every axis (x {x}, y {y}, psi {psi}) and LRL has no more diverged plus heading_lost rollouts than L"
             ).format(**bench.PAPER_REDUCTION)


# --- bookkeeping (pure) ------------------------------------------------------------------------------------------

def many_counts(text: str) -> list[int]:
    """`--many N[,N...]`: distinct run counts 1 to 4096."""
    parts = [p.strip() for p in text.split(",")]
    if not all(p.isdigit() and 1 <= int(p) <= 4096 for p in parts) or len(set(parts)) != len(parts):
        raise argparse.ArgumentTypeError(f"expected distinct comma-separated counts 1 to 4096, got {text!r}")
    return [int(p) for p in parts]


def many_seeds(n: int, first: int = FIRST_SEED) -> list[int]:
    """The N seeds of one many-run: `first` to `first` + N - 1."""
    return list(range(first, first + n))


def deal(seeds: list[int], processes: int) -> list[list[int]]:
    """`seeds` dealt round-robin to at most `processes` workers (none left empty)."""
    k = max(1, min(processes, len(seeds)))
    return [seeds[i::k] for i in range(k)]


def core_split(cores: list[int], workers: int) -> list[list[int]]:
    """Each worker's share of `cores`: contiguous, as equal as the counts allow, every core used once."""
    bounds = np.linspace(0, len(cores), workers + 1).round().astype(int)
    return [cores[a:b] or [cores[i % len(cores)]] for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:]))]


def worker_env(threads: int, base: dict | None = None) -> dict:
    """The environment of a worker with `threads` threads: OMP/MKL/OpenBLAS at `threads`, XLA's Eigen pool off when
    one thread (appended to any XLA_FLAGS already set)."""
    env = dict(os.environ if base is None else base)
    env.update({name: str(threads) for name in THREAD_VARS})
    if threads == 1:
        env["XLA_FLAGS"] = " ".join(f for f in (env.get("XLA_FLAGS", ""), "--xla_cpu_multi_thread_eigen=false") if f)
    return env


def count_reached(per_seed: list[dict]) -> int:
    """How many seeds' final policies beat the paper's reductions on test (`reached`)."""
    return sum(1 for r in per_seed if r["reached"])


def per_hour(count: int, wall_s: float) -> float:
    """`count` policies in `wall_s` seconds, as policies per hour."""
    return count / wall_s * 3600.0


def many_entry(n: int, library: str, wall_s: float, per_seed: list[dict], **extra) -> dict:
    """One `many` entry: n, library, wall_s, reached, policies_per_hour, trained_per_hour, reached_share, seeds,
    per_seed, plus `extra`."""
    reached = count_reached(per_seed)
    return {"n": n, "library": library, "wall_s": wall_s, "reached": reached,
            "policies_per_hour": per_hour(reached, wall_s), "trained_per_hour": per_hour(len(per_seed), wall_s),
            "reached_share": reached / len(per_seed), "seeds": [r["seed"] for r in per_seed], "per_seed": per_seed,
            **extra}


def merge_many(existing: dict, entries: list[dict]) -> dict:
    """`existing` (a time-to-quality report) with `entries` in its `many` list, replacing those of the same (n,
    library) and keeping the others (sorted by n, then library) and every other field."""
    new = {(e["n"], e["library"]) for e in entries}
    kept = [e for e in existing.get("many", []) if (e["n"], e["library"]) not in new]
    many = sorted(kept + list(entries), key=lambda e: (e["n"], e["library"]))
    return {**{k: v for k, v in existing.items() if k != "many"}, "many": many}


def write_merged(path: Path, existing: dict, entries: list[dict]) -> dict:
    """Write `merge_many(existing, entries)` with `many_goal` to `path`; the file keeps `existing`'s provenance
    (its other fields came from other runs; each entry carries its own run's). Returns what was written."""
    from auvjax import files
    from auvjax import report as reports

    merged = merge_many(existing, files.finite_json(entries))
    merged["many_goal"] = goal(merged["many"])
    return reports.write(path, merged, prov=existing.get(reports.KEY))


def goal(many: list[dict], n: int = 32, factor: float = 10.0) -> dict | None:
    """Issue 33's goal at N = `n`: auvjax's policies per hour at least `factor` x sbx's, and its reached share no
    lower; None unless both libraries ran at `n`."""
    at = {e["library"]: e for e in many if e["n"] == n}
    if not all(lib in at for lib in LIBRARIES):
        return None
    a, s = at["auvjax"], at["sbx"]
    ratio = a["policies_per_hour"] / s["policies_per_hour"] if s["policies_per_hour"] else None
    return {"n": n, "factor": factor, "policies_per_hour_ratio": ratio,
            "policies_per_hour_met": a["policies_per_hour"] >= factor * s["policies_per_hour"] and a["reached"] > 0,
            "reached_share": {"auvjax": a["reached_share"], "sbx": s["reached_share"]},
            "reached_share_met": a["reached_share"] >= s["reached_share"]}


def markdown_lines(many: list[dict]) -> list[str]:
    """The many-runs table (and the goal line at N = 32) as Markdown lines (`auvjax.report` helpers)."""
    from auvjax import report

    rows = [(e["n"], e["library"], f"{e['wall_s']:.0f}", f"{e['reached']} of {e['n']}",
             f"{e['policies_per_hour']:.1f}", f"{e['trained_per_hour']:.1f}", e["split"]) for e in many]
    lines = report.table(("N", "library", "wall_s", "reached on test", "policies at the paper's quality per hour",
                          "trained per hour", "how"), rows)
    g = goal(many)
    if g is not None:
        ratio = "n/a" if g["policies_per_hour_ratio"] is None else f"{g['policies_per_hour_ratio']:.1f}x"
        lines += [""] + report.paragraph(
            f"At N = {g['n']}: auvjax delivers {ratio} sbx's policies per hour (goal {g['factor']:g}x: "
            f"{'met' if g['policies_per_hour_met'] else 'not met'}); reached share auvjax "
            f"{g['reached_share']['auvjax']:.0%}, sbx {g['reached_share']['sbx']:.0%} (goal no lower: "
            f"{'met' if g['reached_share_met'] else 'not met'}).")
    return lines


# --- the two ways of training N seeds ------------------------------------------------------------------------------

def sweep_command(seeds: list[int], out: Path, episodes: int | None, extra=()) -> list[str]:
    """`python -m auvjax.sweep` training `seeds` of the paper preset in one program into `out`, cold (`extra`: more
    sweep flags, for example one `--grid=NAME=V` per setting)."""
    # one seed as a count from --seed: the sweep reads a lone number as a count of seeds from 0
    chosen = ["--seeds", "1", "--seed", str(seeds[0])] if len(seeds) == 1 else ["--seeds", ",".join(map(str, seeds))]
    cmd = [sys.executable, "-m", "auvjax.sweep", "--preset", "paper", *chosen,
           "--out", str(out), "--compile-cache", "off", "--no-progress", "--no-plot", *extra]
    return cmd + (["--episodes", str(episodes), "--num-chunks", "1"] if episodes is not None else [])


def train_auvjax(seeds: list[int], work: Path, episodes: int | None, example, extra=()) -> tuple[float, dict, dict]:
    """Run the sweep (`extra`: more sweep flags); (wall_s, {seed: actor params}, how it ran)."""
    from flax import serialization

    from auvjax import files

    cmd = sweep_command(seeds, work / "sweep", episodes, extra)
    t = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t
    actors = serialization.msgpack_restore((work / "sweep" / "actors.msgpack").read_bytes())
    members = files.read_json(work / "sweep" / "members.json")
    params = {int(m["seed"]): serialization.from_state_dict(example, actors[str(m["member"])]) for m in members}
    how = {"split": f"one sweep program, {len(seeds)} members vmapped, sharded over {os.cpu_count()} CPU devices",
           "command": shlex.join(["python", *cmd[1:]])}
    return wall, params, how


def train_sbx(seeds: list[int], work: Path, episodes: int | None, example,
              rate_weight: float = 0.0) -> tuple[float, dict, dict]:
    """Run the sbx workers side by side (`rate_weight`: the environment's action-rate penalty in the reward); (wall_s,
    {seed: actor params}, how it ran)."""
    from flax import serialization

    cores = sorted(os.sched_getaffinity(0))
    jobs = deal(seeds, os.cpu_count() or 1)
    shares = core_split(cores, len(jobs))
    t = time.perf_counter()
    procs = []
    for job, share in zip(jobs, shares):
        cmd = ["taskset", "--cpu-list", ",".join(map(str, share)), sys.executable, __file__, "worker",
               ",".join(map(str, job)), str(work), str(episodes or 0), repr(float(rate_weight))]
        procs.append(subprocess.Popen(cmd, env=worker_env(len(share))))
    codes = [p.wait() for p in procs]
    wall = time.perf_counter() - t
    if any(codes):
        raise RuntimeError(f"an sbx worker failed (exit codes {codes})")
    params = {s: serialization.from_bytes(example, (work / f"sbx-{s}.msgpack").read_bytes()) for s in seeds}
    how = {"split": f"{len(jobs)} processes side by side, {'/'.join(str(len(s)) for s in shares)} core(s) each",
           "processes": len(jobs), "cores": shares, "seeds_per_process": jobs,
           "thread_settings": {**{v: "cores of the process" for v in THREAD_VARS},
                               "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false at one core",
                               "affinity": "taskset --cpu-list with the process's cores"}}
    return wall, params, how


def worker_config(cfg, rate_weight: float):
    """`cfg` with the environment's action-rate penalty in the reward at `rate_weight` (sbx's smoothing knob)."""
    return cfg.replace(env=cfg.env.replace(rate_weight=rate_weight))


def worker(seeds: list[int], work: Path, episodes: int, rate_weight: float) -> None:
    """An sbx worker: train each seed for the preset's budget (the reward's `rate_weight` set), one after the other,
    and save its actor."""
    from bench_peers import SbxRun, bench_config
    from flax import serialization

    from auvjax import cli, files

    cli.use_compile_cache("off")
    cfg = worker_config(bench_config(episodes or None), rate_weight)
    for seed in seeds:
        t = time.perf_counter()
        run = SbxRun(cfg, seed)
        run.model.learn(total_timesteps=run.hp["total_timesteps"], log_interval=None)
        files.write_bytes(work / f"sbx-{seed}.msgpack", serialization.to_bytes(run.actor_params()))
        print(f"  sbx seed {seed} trained in {time.perf_counter() - t:.1f} s (pid {os.getpid()}, cores "
              f"{sorted(os.sched_getaffinity(0))})", flush=True)


def save_actors(folder: Path, params: dict) -> None:
    """Each seed's final actor parameters as folder/SEED.msgpack (flax serialization)."""
    from flax import serialization

    from auvjax import files

    files.ensure_dir(folder)
    for seed, p in params.items():
        files.write_bytes(folder / f"{seed}.msgpack", serialization.to_bytes(p))


def cpu() -> str:
    """This machine's CPU model and core count, as bench reports name it."""
    env = bench.environment(bench.load_average())
    return f"{env['cpu_model']}, {env['cpu_count']} cores"


TRAIN = {"auvjax": train_auvjax, "sbx": train_sbx}


# --- the mode ---------------------------------------------------------------------------------------------------

def test_comparisons(bp, evaluator, lib: str, params: dict, bases: dict | None = None):
    """Per seed of `params` ({seed: actor params}), in seed order: (seed, LRL's test run (per_rollout, diverged),
    its comparison with L and the oracle on the seed's test stream, bench_peers' compact form of it). `bases`
    ({seed: (L's run, the oracle's)}) keeps the base runs of a seed across calls (filled as needed)."""
    from auvjax.evaluation import comparison

    bases = {} if bases is None else bases
    for seed, p in sorted(params.items()):
        if seed not in bases:
            bases[seed] = (evaluator.base(seed, "test"), evaluator.base(seed, "test", "oracle"))
        run = evaluator.learned(lib, seed, "test", p)
        result = comparison(bases[seed][0], run, bases[seed][1])
        yield seed, run, result, bp._compact(result)


def evaluate(bp, evaluator, lib: str, params: dict, bases: dict | None = None) -> list[dict]:
    """Each seed's final policy on its test stream (bench_peers' Evaluator): reached, reductions, control effort
    (`bases`: as `test_comparisons`)."""
    return [{"seed": seed, "reached": bench.beats_paper(result["paired"], result["L"], result["LRL"]),
             "test_reduction": c["reduction_of_means"], "test_reduction_median": c["reduction_median"],
             "outcomes": c["outcomes"], "rate_over_oracle": rate_over_oracle(c["control"])}
            for seed, _, result, c in test_comparisons(bp, evaluator, lib, params, bases)]


def run(bp, args, ttq_path: Path | None, command: str) -> int:
    """The mode: for each N, train both libraries, evaluate on test, merge `many` into the time-to-quality JSON
    after every N (so a stopped run keeps what finished)."""
    from auvjax import cli, files, provenance
    from auvjax import report as reports

    cfg, (_, n_test) = args.cfg, args.eval_rollouts
    libs = list(args.libraries)
    evaluator = bp.Evaluator(args.cfgs, libs, 1, n_test)
    examples = {lib: bp.example_params(lib, cfg) for lib in libs}
    load = bench.load_average()
    print(f"many runs: N = {args.many}, seeds from {FIRST_SEED}; {', '.join(libs)}; {n_test} test rollouts; "
          f"{os.cpu_count()} CPUs, load average {load}", flush=True)
    entries, shown, bases = [], [], {}  # bases: each seed's L and oracle test runs, shared by every N and library
    for n in args.many:
        seeds = many_seeds(n)
        for lib in libs:
            with tempfile.TemporaryDirectory(prefix=f"many-{lib}-{n}-") as work:
                wall, params, how = TRAIN[lib](seeds, Path(work), args.episodes, examples[lib])
            save_actors(ACTORS / f"{lib}-n{n}", params)
            per_seed = evaluate(bp, evaluator, lib, params, bases)
            entry = many_entry(n, lib, wall, per_seed, **how, bench_command=command, criterion=CRITERION,
                               clock=CLOCK, budget_vector_steps=cfg.total_steps, num_envs=cfg.num_envs,
                               test_rollouts=n_test, load_avg_1min_end=bench.load_average(),
                               provenance=provenance.record())
            entries.append(entry)
            print(f"N = {n} {lib}: {wall:.1f} s wall, {entry['reached']} of {n} reached on test, "
                  f"{entry['policies_per_hour']:.1f} policies per hour ({how['split']})", flush=True)
        if ttq_path is not None:
            with cli.writing(bp.PROG, "--ttq-json", ttq_path):
                shown = write_merged(ttq_path, bp.read_ttq_json(ttq_path) or {}, entries)["many"]
            print(f"merged `many` ({len(entries)} entries) into {ttq_path}", flush=True)
    json_path, _ = bp.output_paths(args.out)
    md = json_path.with_name(f"{json_path.stem}_many.md")
    with cli.writing(bp.PROG, "--out", md):
        files.write_text(md, reports.document(
            reports.header("Trained policies at the paper's quality per hour", command, f"CPU: {cpu()}",
                           prov=provenance.record()) + reports.paragraph(CLOCK + ".", CRITERION + ".")
            + markdown_lines(shown or entries)))
    print(f"wrote {md}")
    g = goal(entries)
    if g is not None:
        print(f"goal at N = 32: policies per hour ratio {g['policies_per_hour_ratio']}, met "
              f"{g['policies_per_hour_met']}; reached share {g['reached_share']}, met {g['reached_share_met']}")
    return 0


if __name__ == "__main__" and len(sys.argv) == 6 and sys.argv[1] == "worker":
    worker([int(s) for s in sys.argv[2].split(",")], Path(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5]))
