"""`python -m auvjax.bench train` and `ttq`: the default trainer's throughput, TD3 update speed and GFLOP/s, and the
time to the paper's quality per seed, cold and warm (the package docstring says what each measures)."""

from __future__ import annotations

import argparse
import math
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import cli, config, files
from auvjax.bench.report import environment, write_json
from auvjax.metrics import AXES
from auvjax.train import percent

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
        write_json(out, report)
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
    write_json(path, report if peers is None else {**report, "peers": peers})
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
        write_json(out, time_to_quality_report(block, environment(), args.command_line))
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

