"""Sample efficiency: which TD3 variations reach the paper's reductions in fewer vector steps and seconds.

    python experiments/sample_efficiency.py [--seeds 820,821,822] [--candidates NAME,...] [--out experiments/results]

Each candidate is the `paper-td3` preset (the default when the study ran) with one change (or a combination):
the update-to-data ratio, the batch size, the target-update schedule, the actor loss on min(Q1, Q2), LayerNorm
in the critics, resetting diverged environments at once, the warm-up length, the policy delay. Every candidate
trains on each seed with the time-to-quality stop rule of `python -m auvjax.bench train` (`bench.time_to_quality`:
after every chunk, 5% of the budget, L and LRL on the seed's VALIDATION stream; stop at the first chunk that
beats the paper's reductions with no more lost rollouts than L). The choice looks at validation only: the
vector steps to that stop (a count, the same on any machine) and the training seconds per vector step of the
candidate, measured side by side in this run. The test stream of these development seeds is evaluated once at
the stop (16 rollouts) and only printed in the JSON, never used. The headline time-to-quality figures come from
fresh seeds (`experiments/bench_peers.py`, `python -m auvjax.bench train`).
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

from auvjax import bench, cli, report  # noqa: E402
from auvjax.files import read_json  # noqa: E402
from auvjax.streams import stream_key  # noqa: E402
from auvjax.sweep.spec import Fields  # noqa: E402
from auvjax.train import preset_config  # noqa: E402
from auvjax.trainer import compile_trainer, make_trainer  # noqa: E402

PROG = "python experiments/sample_efficiency.py"
# name -> field overrides on BASE_PRESET (one change each; "faithful" is the preset itself)
CANDIDATES: dict[str, dict] = {
    "faithful": {},
    "actor-min-q": {"actor_q": "min"},
    "target-every-step": {"target_update": "critic-every-step"},
    "critic-layer-norm": {"critic_layer_norm": True},
    "reset-diverged": {"reset_diverged": True},
    "utd-1": {"updates_per_step": 1},
    "utd-4": {"updates_per_step": 4},
    "batch-128": {"batch_size": 128},
    "batch-512": {"batch_size": 512},
    "warmup-50": {"warmup_steps": 50},
    "policy-delay-1": {"policy_delay": 1},
    "xi-0.02": {"xi": 0.02},
}


BASE_PRESET = "paper-td3"  # the default preset when the study ran (TD3's published batch 256 and xi 0.005)
FIELDS = Fields(preset_config(BASE_PRESET))


def candidate_config(overrides: dict):
    """The study's base preset with `overrides` (field name -> value) applied."""
    return FIELDS.apply(FIELDS.base, overrides)


def step_seconds(cfg, repeats: int = 3) -> float:
    """Best-of-`repeats` wall seconds per vector step of one compiled training chunk after warm-up (updates on); the
    programs the time-to-quality run just compiled, loaded from the executable cache when it is on."""
    key = stream_key(0, "train")
    init, chunk, _ = compile_trainer(make_trainer(cfg), key, cfg)
    state = jax.block_until_ready(chunk(init(key, cfg), cfg)[0])  # passes the warm-up
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        state = jax.block_until_ready(chunk(state, cfg)[0])
        best = min(best, time.perf_counter() - t)
    return best / cfg.chunk_steps


def summarize_candidate(name: str, overrides: dict, block: dict, per_step_s: float) -> dict:
    """One candidate's row: per seed the validation stop (vector steps, seconds), and their medians."""
    rows = block["per_seed"]
    reached = [r for r in rows if r["reached_s"] is not None]
    steps = [r["vector_steps"] if r["reached_s"] is not None else float("inf") for r in rows]
    seconds = [r["reached_s"] if r["reached_s"] is not None else float("inf") for r in rows]
    finite = lambda x: float(x) if np.isfinite(x) else None
    return {"name": name, "overrides": overrides, "seeds_reached": len(reached), "seeds": len(rows),
            "median_steps_to_reach": finite(np.median(steps)), "median_reached_s": finite(np.median(seconds)),
            "compile_s": block["compile_s"], "s_per_vector_step": per_step_s,
            "estimated_train_s": finite(np.median(steps) * per_step_s),
            "per_seed": [{"seed": r["seed"], "reached": r["reached_s"] is not None, "vector_steps": r["vector_steps"],
                          "train_s": r["train_s"], "validation_history": r["validation_history"],
                          "dev_test_reduction": r["test_reduction"]} for r in rows]}


def merge_rows(path: Path, rows: list[dict], seeds: list[int]) -> list[dict]:
    """The candidates of an earlier run in `path` on the same seeds, with those run now replaced (by name) and the
    new ones appended: one study may be run in parts."""
    if not path.exists():
        return rows
    earlier = read_json(path)
    if earlier.get("seeds") != list(seeds):
        return rows
    now = {r["name"] for r in rows}
    kept = [{"command": earlier["command"], **r} for r in earlier["candidates"] if r["name"] not in now]
    return kept + rows


def format_markdown(rows: list[dict], meta: dict) -> str:
    """The study as a markdown table, ranked by the estimated training seconds to reach on validation."""
    env = meta["environment"]
    lines = report.header(
        f"Sample efficiency: TD3 variations on the {BASE_PRESET} preset",
        meta["command"], "One study, run in parts; each row records its own command. "
        f"1-minute load average at the start {env['load_avg_1min_start']}, at the end {env['load_avg_1min_end']}.",
        prov=meta.get(report.KEY))
    lines += report.paragraph(
        f"Development seeds {meta['seeds']}, {meta['validation_rollouts']} validation rollouts per chunk; the stop "
        "rule of `bench train` (validation only). `steps` is a count of vector steps (the same on any machine); "
        "`s/step` is this run's training time per vector step of the candidate's chunk (best of 3, side by side: "
        "anything else running on the machine moves it); `est. train s` = median steps x s/step, the ranking; "
        "`compile s` (init and chunk programs) is about the same program for every candidate, but it is read from "
        "the persistent compilation cache when an earlier candidate compiled the same program (a change of a traced "
        "field such as xi) and moves with the machine's load, so it is shown apart and not ranked on; `reached s` is "
        "the measured clock at the stop (compile included).")
    fmt = lambda x, f: "-" if x is None else format(x, f)

    def row(r):
        per = " / ".join(str(p["vector_steps"]) if p["reached"] else f"never ({p['vector_steps']})"
                         for p in r["per_seed"])
        return [r["name"], ", ".join(f"{k}={v}" for k, v in r["overrides"].items()) or f"({BASE_PRESET} preset)",
                f"{r['seeds_reached']}/{r['seeds']}", per, fmt(r["median_steps_to_reach"], ".0f"),
                f"{1e3 * r['s_per_vector_step']:.2f}", f"{r['compile_s']:.1f}", fmt(r["estimated_train_s"], ".1f"),
                fmt(r["median_reached_s"], ".1f")]

    order = sorted(rows, key=lambda r: (r["estimated_train_s"] is None, r["estimated_train_s"] or 0.0))
    lines += report.table(["candidate", "change", "seeds reached", "steps to reach (per seed)", "median steps",
                           "s/step (ms)", "compile s", "est. train s", "median reached s"], map(row, order))
    return report.document(lines)


def parse(argv) -> argparse.Namespace:
    """Command-line options."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=bench._seed_list, default=[820, 821, 822], metavar="S,S,S",
                   help="development seeds (never the headline ones) [default: 820,821,822]")
    p.add_argument("--candidates", default=",".join(CANDIDATES),
                   help=f"comma-separated candidates from {', '.join(CANDIDATES)}, or NAME=FIELD:VALUE+FIELD:VALUE "
                        "for a combination [default: all]")
    p.add_argument("--validation-rollouts", type=cli.bounded(int, 1, 1 << 20), default=64, metavar="N",
                   help="validation scenarios per seed and chunk (1 to 1048576) [default: 64]")
    p.add_argument("--out", default="experiments/results", help="output folder [default: experiments/results]")
    cli.add_compile_cache_flag(p)
    args = p.parse_args(argv)
    args.chosen = {}
    for item in args.candidates.split(","):
        name, _, combo = item.partition("=")
        if combo:
            try:
                args.chosen[name] = dict(_override(part) for part in combo.split("+"))
            except cli.UsageError as err:
                p.error(str(err))
        elif name in CANDIDATES:
            args.chosen[name] = CANDIDATES[name]
        else:
            p.error(f"argument --candidates: unknown candidate {name!r} (one of {', '.join(CANDIDATES)}, or "
                    "NAME=FIELD:VALUE+...)")
    args.out = cli.output_dir(PROG, "--out", args.out)
    return args


def _override(text: str) -> tuple[str, object]:
    """FIELD:VALUE of a combination, the value parsed and checked like the sweep's (bounds, choices)."""
    raw, _, value = text.partition(":")
    name = FIELDS.name(raw, "--candidates")
    return name, FIELDS.parse(name, value, "--candidates")


def main(argv=None) -> int:
    """Run every candidate on every seed and write sample_efficiency.md/.json."""
    args = parse(sys.argv[1:] if argv is None else argv)
    cli.use_compile_cache(args.compile_cache)
    env = bench.environment(bench.load_average())
    rows = []
    for name, overrides in args.chosen.items():
        cfg = candidate_config(overrides)
        print(f"== {name}: {overrides or BASE_PRESET + ' preset'}", flush=True)
        block = bench.time_to_quality(cfg, args.seeds, args.validation_rollouts, 16)
        rows.append(summarize_candidate(name, overrides, block, step_seconds(cfg)))
        r = rows[-1]
        print(f"   median steps {r['median_steps_to_reach']}, {1e3 * r['s_per_vector_step']:.2f} ms/step, "
              f"est. train {r['estimated_train_s']} s", flush=True)
    env["load_avg_1min_end"] = bench.load_average()
    for r in rows:
        r["command"] = command_line()
    stem = args.out / "sample_efficiency"
    rows = merge_rows(stem.with_suffix(".json"), rows, args.seeds)
    meta = {"command": " ; ".join(dict.fromkeys(r["command"] for r in rows)), "environment": env,
            "seeds": args.seeds, "validation_rollouts": args.validation_rollouts, "stop_rule": bench.CRITERION}
    with cli.writing(PROG, "--out", stem):
        report.write(stem.with_suffix(".json"), {**meta, "candidates": rows},
                     lambda res: format_markdown(res["candidates"], res), compact=True)
    print(format_markdown(rows, meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
