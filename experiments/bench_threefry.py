"""The trainer's threefry as JAX's rolled CPU loop against unrolled (`threefry`, auvjax/threefry.py), side by side
on the `paper` chunk.

    python experiments/bench_threefry.py [--pairs 3] [--rounds 15] [--out experiments/results/bench_threefry.json]

1. Compile: each lowering's init and chunk (the `paper` preset with `threefry` rolled or unrolled, the compilation
   cache off) are lowered and compiled in a fresh process, the two alternated `--pairs` times (rolled first, then
   unrolled first, and so on), so a drift in the machine's speed falls on both: compile seconds of each program
   and the chunk's kernel count. The last pair's executables are serialized to a temporary folder.
2. Run: one process loads both lowerings' executables, starts each from seed 500's train stream and runs them
   alternated chunk by chunk for `--rounds` rounds (the order reversed every round), so both meet the same moment
   of the machine: wall milliseconds per vector step of every round after the first (whose 200 warm-up steps make
   no updates), each round's unrolled / rolled ratio, and whether the two train states are the same bits after
   the last round (they are when the float results are).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
import re
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from auvjax import bench, cli
from auvjax import report as reports

PROG = "python experiments/bench_threefry.py"
SEED = 500


def _config(lowering: str):
    from auvjax.train import preset_config

    return dataclasses.replace(preset_config("paper"), threefry=lowering)


def compile_child(lowering: str, pickle_path: str) -> dict:
    """Compile `lowering`'s init and chunk in this process, serialize both to `pickle_path`; their compile figures."""
    import jax
    from jax.experimental import serialize_executable

    from auvjax.streams import stream_key
    from auvjax.trainer import make_trainer

    cli.use_compile_cache("off")
    cfg = _config(lowering)
    trainer = make_trainer(cfg)
    t = time.perf_counter()
    init = jax.jit(trainer.init).lower(stream_key(SEED, "train"), cfg).compile()
    init_s = time.perf_counter() - t
    t = time.perf_counter()
    chunk = jax.jit(trainer.chunk, donate_argnums=0).lower(init.out_info, cfg).compile()
    chunk_s = time.perf_counter() - t
    with open(pickle_path, "wb") as f:
        pickle.dump([serialize_executable.serialize(p) for p in (init, chunk)], f)
    return {"threefry": lowering, "init_compile_s": init_s, "chunk_compile_s": chunk_s,
            "kernels": len(re.findall(r" fusion\(", chunk.as_text()))}


def run_alternated(pickles: dict[str, str], rounds: int) -> dict:
    """Load each lowering's executables and run them alternated chunk by chunk from the same seed: per-round ms per
    vector step, the unrolled / rolled ratios, and whether the final train states are the same bits."""
    import jax
    from jax.experimental import serialize_executable

    from auvjax import threefry
    from auvjax.streams import stream_key

    programs, states = {}, {}
    for lowering, path in pickles.items():
        with open(path, "rb") as f:
            programs[lowering] = [serialize_executable.deserialize_and_load(*p) for p in pickle.load(f)]
        states[lowering] = programs[lowering][0](stream_key(SEED, "train"), _config(lowering))
    ms = {lowering: [] for lowering in pickles}
    order = list(pickles)
    for r in range(rounds):
        for lowering in order if r % 2 == 0 else order[::-1]:
            cfg = _config(lowering)
            t = time.perf_counter()
            states[lowering] = jax.block_until_ready(programs[lowering][1](states[lowering], cfg)[0])
            if r > 0:  # the first chunk holds the warm-up steps without updates
                ms[lowering].append(1000 * (time.perf_counter() - t) / cfg.chunk_steps)
    raw = lambda s: [np.asarray(x) for x in jax.tree.leaves(threefry.keys_as_data(s))]
    same = all(np.array_equal(a, b) for a, b in zip(raw(states["unrolled"]), raw(states["rolled"])))
    ratios = [u / r for u, r in zip(ms["unrolled"], ms["rolled"])]
    return {"ms_per_vector_step": ms, "unrolled_over_rolled_per_round": ratios,
            "median_ms_per_vector_step": {k: float(np.median(v)) for k, v in ms.items()},
            "median_ratio": float(np.median(ratios)), "rounds_unrolled_faster": sum(x < 1 for x in ratios),
            "same_state_bits": bool(same), "chunks_each": rounds}


def main(argv=None) -> int:
    """Compile both lowerings in alternated fresh processes, run them alternated in one; print and write it all."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=cli.bounded(int, 1, 20), default=3, help="rolled/unrolled compile pairs (1 to 20)")
    p.add_argument("--rounds", type=cli.bounded(int, 2, 100), default=15,
                   help="alternated chunks of each lowering in the run (2 to 100; the first is not timed)")
    p.add_argument("--out", default="experiments/results/bench_threefry.json", help="the JSON to write")
    p.add_argument("--child", nargs=2, metavar=("LOWERING", "PICKLE"), help=argparse.SUPPRESS)
    argv = sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(compile_child(*args.child)))
        return 0
    out = cli.output_file(PROG, "--out", args.out)
    env_at_start = bench.environment()
    compiles = {"rolled": [], "unrolled": []}
    with tempfile.TemporaryDirectory() as tmp:
        pickles = {m: str(Path(tmp) / f"{m}.pkl") for m in compiles}
        for i in range(args.pairs):
            for mode in ("rolled", "unrolled") if i % 2 == 0 else ("unrolled", "rolled"):
                proc = subprocess.run([sys.executable, __file__, "--child", mode, pickles[mode]],
                                      capture_output=True, text=True)
                if proc.returncode != 0:
                    cli.fail(PROG, f"the {mode} process exited with {proc.returncode}: {proc.stderr.strip()[-300:]}")
                c = json.loads(proc.stdout.splitlines()[-1])
                compiles[mode].append(c)
                print(f"{mode:>8}: init compile {c['init_compile_s']:.1f} s, chunk compile {c['chunk_compile_s']:.1f} "
                      f"s, {c['kernels']} kernels", flush=True)
        cli.use_compile_cache("off")
        run = run_alternated(pickles, args.rounds)
    summary = {m: {"median_init_compile_s": float(np.median([c["init_compile_s"] for c in cs])),
                   "median_chunk_compile_s": float(np.median([c["chunk_compile_s"] for c in cs])),
                   "kernels": cs[0]["kernels"], "median_ms_per_vector_step": run["median_ms_per_vector_step"][m]}
               for m, cs in compiles.items()}
    report = {"command": shlex.join(["python", "experiments/bench_threefry.py", *argv]), "environment": env_at_start,
              "seed": SEED, "compiles": compiles, "run": run, "summary": summary,
              "unrolled_over_rolled_time_per_step": run["median_ratio"], "same_state_bits": run["same_state_bits"]}
    with cli.writing(PROG, "--out", out):
        reports.write(out, report)
    for m, s in summary.items():
        print(f"{m:>8}: median {s['median_ms_per_vector_step']:.3f} ms per vector step, init compile "
              f"{s['median_init_compile_s']:.1f} s, chunk compile {s['median_chunk_compile_s']:.1f} s, "
              f"{s['kernels']} kernels")
    rounds = len(run["unrolled_over_rolled_per_round"])
    print(f"unrolled / rolled time per vector step: median {run['median_ratio']:.3f} over {rounds} "
          f"rounds ({run['rounds_unrolled_faster']} faster); the same train state after {args.rounds} chunks each: "
          f"{run['same_state_bits']}")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
