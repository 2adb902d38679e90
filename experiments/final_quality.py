"""Final quality: which of sbx's visible differences make its compensator better after the full budget.

    python experiments/final_quality.py [--seeds 860,861,862,863] [--candidates NAME,...]
                                        [--out experiments/results/final_quality]

`experiments/bench_peers.py` found sbx's TD3 ending 2-4x lower in per-scenario MSE than auvjax's after the same
budget, and lists the differences between the two setups. Each candidate here is the `paper` preset as it was when
the study ran (the actor on Q1: STUDY_BASE) with one of those differences (or all of them) and is trained for the
whole budget by `python -m auvjax.sweep`: one static point, its seeds as the population, into OUT/<name>/. A folder
whose sweep has the same resolved config (its config.json) and seeds is read, not retrained, so the study may be
run in parts (the committed folders keep the sweeps' tables and configs; their `best/` checkpoints and
actors.msgpack are left out of the repository). Everything is read off the
validation stream (each sweep's members.json); differences to the base preset are paired by seed, on the same
validation scenarios. Nothing is evaluated on test: this study only explains, the headline is the peer benchmark's.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from common import command_line, pct, write_json  # noqa: E402

from auvjax import cli, files  # noqa: E402
from auvjax.bench import _seed_list, environment  # noqa: E402
from auvjax.config import config_to_dict, json_value  # noqa: E402
from auvjax.metrics import AXES  # noqa: E402
from auvjax.stats import mean_ci  # noqa: E402
from auvjax.sweep.spec import Fields, format_value  # noqa: E402
from auvjax.train import preset_config  # noqa: E402

PROG = "python experiments/final_quality.py"
PRESET = "paper"
STUDY_BASE = {"actor_q": "q1"}  # the preset's default when the study ran; the study chose min(Q1, Q2) since
FIELDS = Fields(preset_config(PRESET))
SBX = {"actor_init": "default", "warmup_action": "uniform", "target_update": "critic-every-step", "actor_q": "min",
       "reset_diverged": True}
# name -> field overrides on the preset; the first is the base every other one is paired against
CANDIDATES: dict[str, dict] = {
    "base": {},
    "actor-default-init": {"actor_init": "default"},
    "uniform-warmup": {"warmup_action": "uniform"},
    "target-every-step": {"target_update": "critic-every-step"},
    "actor-min-q": {"actor_q": "min"},
    "reset-diverged": {"reset_diverged": True},
    "sbx-like": SBX,
    "sbx-like-no-caps": {**SBX, "caps_temporal": 0.0, "caps_spatial": 0.0},
}


def study_overrides(overrides: dict) -> dict:
    """A candidate's changes on top of the study's base (STUDY_BASE)."""
    return {**STUDY_BASE, **overrides}


def sweep_command(overrides: dict, seeds: list[int], out: Path, overwrite: bool) -> list[str]:
    """The `python -m auvjax.sweep` command line of one candidate."""
    flags = [x for k, v in study_overrides(overrides).items() for x in ("--" + k.replace("_", "-"), format_value(v, exact=True))]
    return [sys.executable, "-m", "auvjax.sweep", "--preset", PRESET, *flags, "--seeds", ",".join(map(str, seeds)),
            "--out", str(out), "--no-plot", "--no-progress", *(["--overwrite"] if overwrite else [])]


def finished(folder: Path, overrides: dict, seeds: list[int]) -> bool:
    """Whether `folder` holds the finished sweep of this candidate's resolved config and these seeds."""
    try:
        sweep, trained = files.read_json(folder / "sweep.json"), files.read_json(folder / "config.json")
    except files.FileFormatError:
        return False
    wanted = config_to_dict(FIELDS.apply(FIELDS.base, study_overrides(overrides)))
    return trained == wanted and sweep.get("seeds") == list(seeds) and (folder / "members.json").is_file()


def candidate_row(name: str, overrides: dict, members: list[dict]) -> dict:
    """One candidate's validation figures: per seed and their means over seeds."""
    members = sorted(members, key=lambda m: m["seed"])
    keys = ([f"red_median_{a}" for a in AXES] + [f"LRL_control_rate_{a}" for a in AXES]
            + [f"LRL_saturation_{a}" for a in AXES] + ["LRL_diverged", "LRL_heading_lost", "L_diverged",
                                                         "L_heading_lost", "score", "train_seconds_per_member"])
    per_seed = [{"seed": m["seed"], **{k: m[k] for k in keys}} for m in members]
    mean = {k: mean_ci(np.asarray([p[k] for p in per_seed], float))[0] for k in keys}
    return {"name": name, "overrides": {k: json_value(v) for k, v in overrides.items()}, "per_seed": per_seed,
            "mean": mean, "eval_rollouts": members[0]["eval_rollouts"], "eval_stream": members[0]["eval_stream"]}


def paired_to_base(row: dict, base: dict) -> dict:
    """Per axis, the mean over seeds (and 95% CI) of the candidate's paired median reduction minus the base's."""
    by_seed = {p["seed"]: p for p in base["per_seed"]}
    out = {}
    for a in AXES:
        k = f"red_median_{a}"
        diffs = np.asarray([p[k] - by_seed[p["seed"]][k] for p in row["per_seed"]], float)
        mean, half = mean_ci(diffs)
        out[a] = {"mean": mean, "ci95": half, "per_seed": diffs.tolist()}
    return out


def points(diff: dict) -> str:
    """A paired difference of reductions in percentage points: 'mean +- CI half-width'."""
    half = "" if diff["ci95"] is None else f" ± {100 * diff['ci95']:.1f}"
    return f"{100 * diff['mean']:+.1f}{half}"


def format_markdown(res: dict) -> str:
    """The study as markdown: one row per candidate, validation only."""
    env = res["environment"]
    lines = ["# Final quality: sbx's differences, one at a time, after the full budget", "",
             f"`{res['command']}` on {env['cpu_model']} ({env['cpu_count']} cores); each candidate's sweep command "
             "is in the JSON. The `paper` preset as it was when the study ran (CAPS on, the actor on Q1) with the "
             f"change named, trained for the whole budget, development seeds {res['seeds']}; every figure is on the "
             "VALIDATION stream "
             f"({res['eval_rollouts']} rollouts per seed), nothing on test.", "",
             "`reduction` is the paired median MSE reduction against L (per-rollout ratios, scenarios that diverged "
             "under neither), mean over seeds; `vs base` is its difference to the base preset, paired by seed "
             "(mean, 95% CI over seeds), in percentage points. `rate` is LRL's control rate in y [N/s] and `sat` "
             "its compensator's saturation fraction in y, means over seeds (chatter costs what it buys).", "",
             "| candidate | change | reduction x / y / psi | vs base x | vs base y | vs base psi | rate y | sat y | "
             "LRL lost / diverged (all seeds) | train s per member |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["candidates"]:
        m = r["mean"]
        red = " / ".join(pct(m[f"red_median_{a}"]) for a in AXES)
        vs = ["-" if r["name"] == res["base"] else points(r["vs_base"][a]) for a in AXES]
        lost = sum(p["LRL_heading_lost"] for p in r["per_seed"])
        div = sum(p["LRL_diverged"] for p in r["per_seed"])
        change = ", ".join(f"{k}={v}" for k, v in r["overrides"].items()) or "(preset)"
        lines.append(f"| {r['name']} | {change} | {red} | {' | '.join(vs)} | {m['LRL_control_rate_y']:.0f} | "
                     f"{m['LRL_saturation_y']:.3f} | {lost} / {div} | {m['train_seconds_per_member']:.0f} |")
    return "\n".join(lines) + "\n"


def parse(argv) -> argparse.Namespace:
    """Command-line options."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=_seed_list, default=[860, 861, 862, 863], metavar="S,S,...",
                   help="development seeds (never the headline's) [860,861,862,863]")
    p.add_argument("--candidates", default=",".join(CANDIDATES), metavar="NAME,...",
                   help=f"candidates to train or read, 'base' always among them [{','.join(CANDIDATES)}]")
    p.add_argument("--out", default="experiments/results/final_quality", metavar="DIR",
                   help="study folder: one sweep folder per candidate, final_quality.md/.json "
                        "[experiments/results/final_quality]")
    args = p.parse_args(argv)
    names = [n for n in args.candidates.split(",") if n]
    unknown = [n for n in names if n not in CANDIDATES]
    if unknown:
        p.error(f"argument --candidates: unknown {', '.join(unknown)}; choose from {', '.join(CANDIDATES)}")
    args.candidates = ["base"] + [n for n in dict.fromkeys(names) if n != "base"]
    return args


def main(argv=None) -> int:
    """Train (or read) every candidate's sweep, then write the paired validation table."""
    args = parse(argv)
    out = cli.output_dir(PROG, "--out", args.out)
    rows = []
    for name in args.candidates:
        folder, overrides = out / name, CANDIDATES[name]
        if not finished(folder, overrides, args.seeds):
            cmd = sweep_command(overrides, args.seeds, folder, overwrite=folder.exists())
            print(f"{name}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
            if subprocess.run(cmd).returncode != 0:
                print(f"{PROG}: error: candidate {name}: the sweep failed (its error is above)", file=sys.stderr)
                return 1
        row = candidate_row(name, overrides, files.read_json(folder / "members.json"))
        row["command"] = " ".join(["python", *sweep_command(overrides, args.seeds, folder, False)[1:]])
        rows.append(row)
    for row in rows:
        row["vs_base"] = paired_to_base(row, rows[0])
    res = {"command": command_line(), "environment": environment(), "preset": PRESET, "seeds": args.seeds,
           "stream": "validation", "eval_rollouts": rows[0]["eval_rollouts"], "base": "base", "candidates": rows}
    with cli.writing(PROG, "--out", out):
        write_json(out / "final_quality.json", res)
        files.write_text(out / "final_quality.md", format_markdown(res))
    print(format_markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
