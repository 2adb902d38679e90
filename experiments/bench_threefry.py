"""Threefry lowered as JAX's rolled CPU loop against unrolled (auvjax/threefry.py), side by side on the `paper` chunk.

    python experiments/bench_threefry.py [--pairs 3] [--chunks 3] [--out experiments/results/bench_threefry.json]

Each measurement is a fresh process ($AUVJAX_THREEFRY=rolled or unrolled), the two alternated `--pairs` times (the
first pair's order rolled then unrolled, the next reversed, and so on), so a drift in the machine's speed falls on
both. A process compiles the trainer's init and chunk (the compilation cache off), runs `--chunks` chunks of the
`paper` preset from seed 500's train stream and reports the chunk's compile seconds, its kernel count and the wall
seconds per vector step of every chunk after the first (whose 200 warm-up steps make no updates), plus the last
chunk's critic loss: equal in both modes when the random bits are.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time

import numpy as np

from auvjax import bench, cli, files, threefry

PROG = "python experiments/bench_threefry.py"


def child(chunks: int) -> dict:
    """One process's measurement (run with $AUVJAX_THREEFRY set)."""
    import re

    import jax

    from auvjax.streams import stream_key
    from auvjax.train import preset_config
    from auvjax.trainer import make_trainer

    cli.use_compile_cache("off")
    cfg = preset_config("paper")
    trainer = make_trainer(cfg)
    key = stream_key(500, "train")
    init = jax.jit(trainer.init).lower(key, cfg).compile()
    t = time.perf_counter()
    chunk = jax.jit(trainer.chunk, donate_argnums=0).lower(jax.eval_shape(trainer.init, key, cfg), cfg).compile()
    compile_s = time.perf_counter() - t
    state, seconds = init(key, cfg), []
    for _ in range(chunks):
        t = time.perf_counter()
        state, metrics = chunk(state, cfg)
        jax.block_until_ready(state)
        seconds.append(time.perf_counter() - t)
    return {"unrolled": threefry.UNROLLED, "chunk_compile_s": compile_s,
            "kernels": len(re.findall(r" fusion\(", chunk.as_text())),
            "ms_per_vector_step": [1000 * s / cfg.chunk_steps for s in seconds[1:]],
            "critic_loss": float(metrics["critic_loss"])}


def main(argv=None) -> int:
    """Alternate the two lowerings in fresh processes; print and write the comparison."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=cli.bounded(int, 1, 20), default=3, help="rolled/unrolled pairs (1 to 20)")
    p.add_argument("--chunks", type=cli.bounded(int, 2, 20), default=3, help="chunks per process (2 to 20)")
    p.add_argument("--out", default="experiments/results/bench_threefry.json", help="the JSON to write")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    argv = sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.chunks)))
        return 0
    out = cli.output_file(PROG, "--out", args.out)
    env_at_start = bench.environment()
    runs = {"rolled": [], "unrolled": []}
    for i in range(args.pairs):
        for mode in ("rolled", "unrolled") if i % 2 == 0 else ("unrolled", "rolled"):
            proc = subprocess.run([sys.executable, __file__, "--child", "--chunks", str(args.chunks)],
                                  env={**os.environ, threefry.ENV: mode}, capture_output=True, text=True)
            if proc.returncode != 0:
                cli.fail(PROG, f"the {mode} process exited with {proc.returncode}: {proc.stderr.strip()[-300:]}")
            runs[mode].append(json.loads(proc.stdout.splitlines()[-1]))
            r = runs[mode][-1]
            print(f"{mode:>8}: chunk compile {r['chunk_compile_s']:.1f} s, {r['kernels']} kernels, ms per vector "
                  f"step " + " ".join(f"{x:.2f}" for x in r["ms_per_vector_step"]), flush=True)
    summary = {m: {"median_ms_per_vector_step": float(np.median([x for r in rs for x in r["ms_per_vector_step"]])),
                   "median_chunk_compile_s": float(np.median([r["chunk_compile_s"] for r in rs])),
                   "kernels": rs[0]["kernels"]} for m, rs in runs.items()}
    ratio = summary["unrolled"]["median_ms_per_vector_step"] / summary["rolled"]["median_ms_per_vector_step"]
    same = len({r["critic_loss"] for rs in runs.values() for r in rs}) == 1
    report = {"command": shlex.join(["python", "experiments/bench_threefry.py", *argv]), "environment": env_at_start,
              "runs": runs, "summary": summary, "unrolled_over_rolled_time_per_step": ratio,
              "same_critic_loss": same}
    with cli.writing(PROG, "--out", out):
        files.write_json(out, report)
    for m, s in summary.items():
        print(f"{m:>8}: median {s['median_ms_per_vector_step']:.2f} ms per vector step, chunk compile "
              f"{s['median_chunk_compile_s']:.1f} s, {s['kernels']} kernels")
    print(f"unrolled / rolled time per vector step: {ratio:.2f}; the same critic loss in every process: {same}")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
