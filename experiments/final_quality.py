"""Final quality: candidate changes to the `paper` preset, each trained for the full budget, read on validation.

    python experiments/final_quality.py [--study sbx|authority|schedule|caps|sbx-today|sbx-exact]
                                        [--seeds S,S,...] [--candidates NAME,...] [--out DIR]

Six studies, each a list of candidates paired against its first (`base`):
- `sbx` (issue 15): `experiments/bench_peers.py` found sbx's TD3 ending 2-4x lower in per-scenario MSE than
  auvjax's after the same budget, and lists the differences between the two setups; each candidate is the preset as
  it was when the study ran (the actor on Q1, the action scale 300 / 800 / 40, the actor's learning rate 5e-3) with
  one of those differences, or all of them. Out: experiments/results/final_quality.
- `authority` (issue 12): the compensator's force per unit action in sway. `control_rate_split.py` measures what
  the task needs of a compensator (the oracle's tau minus the nominal law's on the oracle's path): in sway more than
  0.99 x 800 N on 13% of the samples, so a compensator with the old action scale saturates at least that often if
  it tracks like the oracle. Candidates: the old 800 N, 1,200 N (the 600 N sway disturbance plus 25% of the
  ~2.1 kN sway damping at the circle's 2 m/s), and 1,200 N with the whole-command rate penalty; and, for the heading
  rate (the Munk moment's answer to surge jitter, `control_rate_split.py`), the low-pass on the compensator's output
  (0.2 s), CAPS's spatial perturbation 4x wider (sigma 0.2), the observation without the previous action (the
  closed loop's lightly damped 6-10 rad/s modes live in the compensator's memory of its own output), and a penalty
  on the nominal law's heading moment's rate alone (weights 1 and 10: the Munk reaction the psi rate is made of);
  the disturbance observer's estimate d_hat in the observation (alone, with 1,200 N, and with 1,200 N and no
  previous action: the disturbance handed to a compensator without memory); and, for how well the compensator is
  learned at all, the actor's learning rate 1e-3, 3e-4 and 1e-4 (not the paper's 5e-3; 1e-3 also with 1,200 N), 128x128
  networks, and twice the budget.
  Out: experiments/results/final_quality/authority.
- `schedule` (issue 15's final quality: auvjax ends 1.5-1.7x above sbx in x and y MSE per scenario): today's preset
  (the actor at 3e-4) with both learning rates decayed over the budget (`lr_schedule`), linearly or along a half
  cosine to 0, and linearly to a tenth; chosen by issue 12's goal as `authority` is, so smoothness is not traded.
  Out: experiments/results/final_quality/schedule.
- `caps` (issue 15's final quality): the CAPS terms were chosen with the actor at 5e-3, and their price is x and y
  tracking (the `sbx` study); with today's slower actor, do they still buy the smoothness? Today's preset with
  both CAPS weights at 0, and also with 1,200 N in sway (CAPS off saturated sway 11% of the time at 800 N).
  Chosen by issue 12's goal. Out: experiments/results/final_quality/caps.
- `sbx-today` (issue 15's final quality): the `sbx` study's differences again, on today's preset (the actor at 3e-4
  on min(Q1, Q2), which sbx also ascends), since `bench_peers.py` still finds auvjax ending 1.5-1.7x above sbx in x
  and y MSE per scenario: the actor's default initialisation, the uniform warm-up, the target critic after every
  critic step, a diverged environment reset at once, and all of them; both targets after every critic step (what
  sbx does; the `sbx` study's "target-every-step" moved the critic's only), alone and with the other three; and the
  global-norm clip at 2 or none (sbx halves the critic's loss, so the clip of 1 it is given acts on its critic as
  2 does here: Adam does not see the scale; the actor's clip moves with it here). Chosen by issue 12's goal on
  fresh development seeds. Out: experiments/results/final_quality/sbx-today.
- `sbx-exact` (issue 15's final quality): with `bench_peers.py --auvjax-set`, auvjax set up as sbx is, as far as
  its fields reach (the actor's default init, the uniform warm-up, both targets every step, a diverged
  environment reset at once, CAPS off, and sbx's halved critic loss under the same clip of 1: `critic_loss
  half`), came closer to sbx's x and y tracking on two seed sets of three; and sbx given that clip tracked better
  than stock sbx. So: the halved critic loss alone (the critic's clip effectively doubled, the actor's kept), that
  whole setup, and it with the CAPS terms on. Chosen by issue 12's goal on fresh development seeds.
  Out: experiments/results/final_quality/sbx-exact.

Each candidate is trained by `python -m auvjax.sweep`: one static point, its seeds as the population, into
OUT/<name>/. A folder whose sweep has the same resolved config (its config.json) and seeds is read, not retrained,
so a study may be run in parts (the committed folders keep the sweeps' tables and configs; their `best/`
checkpoints and actors.msgpack are left out of the repository). Everything is read off the validation stream (each
sweep's members.json) beside the oracle on the same validation scenarios; differences to the base are paired by
seed. Nothing is evaluated on test: a study chooses, the headline runs report.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from common import command_line, pct  # noqa: E402
from smoothness import GOAL_RATE, GOAL_REDUCTION, GOAL_SATURATION, goal_check, goal_score  # noqa: E402

from auvjax import cli, files, report  # noqa: E402
from auvjax.bench import _seed_list, environment  # noqa: E402
from auvjax.checkpoint import load_config  # noqa: E402
from auvjax.config import config_to_dict, json_value  # noqa: E402
from auvjax.evaluation import eval_sim, oracle_sim  # noqa: E402
from auvjax.metrics import AXES  # noqa: E402
from auvjax.rollout import evaluate  # noqa: E402
from auvjax.streams import stream_key  # noqa: E402
from auvjax.stats import mean_ci  # noqa: E402
from auvjax.sweep.spec import Fields, format_value  # noqa: E402
from auvjax.train import preset_config  # noqa: E402
from auvjax.trainer import TrainConfig  # noqa: E402

PROG = "python experiments/final_quality.py"
PRESET = "paper"
FIELDS = Fields(preset_config(PRESET))
SBX = {"actor_init": "default", "warmup_action": "uniform", "target_update": "critic-every-step", "actor_q": "min",
       "reset_diverged": True}
SBX_EXACT = {"actor_init": "default", "warmup_action": "uniform", "target_update": "every-step", "reset_diverged": True,
             "critic_loss": "half", "caps_temporal": 0.0, "caps_spatial": 0.0}  # on today's preset (min(Q1, Q2))
OLD_SCALE, NEW_SCALE = (300.0, 800.0, 40.0), (300.0, 1200.0, 40.0)
OLD_LR = 5e-3  # the actor's learning rate of the preset when both studies ran (the paper's)
ESTIMATE = {"estimate_disturbance": True, "dob_bandwidth": (10.0, 10.0, 10.0)}  # the paths preset's d_hat


@dataclass(frozen=True)
class Study:
    """A list of candidates (name -> field overrides on `base`, the preset as it was when the study ran; the first
    candidate is the one every other is paired against), its default seeds and output folder, and its title."""

    title: str
    base: dict
    candidates: dict
    seeds: tuple
    out: str
    choose_by_goal: bool = False  # choose by issue 12's goal, the rule of experiments/smoothness.py


STUDIES = {
    "sbx": Study("sbx's differences, one at a time", {"actor_q": "q1", "action_scale": OLD_SCALE, "actor_lr": OLD_LR}, {
        "base": {},
        "actor-default-init": {"actor_init": "default"},
        "uniform-warmup": {"warmup_action": "uniform"},
        "target-every-step": {"target_update": "critic-every-step"},
        "actor-min-q": {"actor_q": "min"},
        "reset-diverged": {"reset_diverged": True},
        "sbx-like": SBX,
        "sbx-like-no-caps": {**SBX, "caps_temporal": 0.0, "caps_spatial": 0.0},
    }, (860, 861, 862, 863), "experiments/results/final_quality"),
    "authority": Study("the compensator's authority in sway, and the heading rate",
                       {"action_scale": OLD_SCALE, "actor_lr": OLD_LR}, {
        "base": {},
        "scale-y-1200": {"action_scale": NEW_SCALE},
        "scale-y-1200-command-rate-0.1": {"action_scale": NEW_SCALE, "rate_weight": 0.1, "nominal_rate_weight": 0.1},
        "lowpass-0.2": {"comp_lowpass": 0.2},
        "caps-sigma-0.2": {"caps_sigma": 0.2},
        "no-previous-action": {"prev_action_obs": False},
        "heading-moment-rate-1": {"nominal_rate_weight": 1.0, "nominal_rate_axes": (0.0, 0.0, 1.0)},
        "heading-moment-rate-10": {"nominal_rate_weight": 10.0, "nominal_rate_axes": (0.0, 0.0, 1.0)},
        "estimate": ESTIMATE,
        "estimate-scale-y-1200": {**ESTIMATE, "action_scale": NEW_SCALE},
        "estimate-scale-y-1200-no-previous-action": {**ESTIMATE, "action_scale": NEW_SCALE, "prev_action_obs": False},
        "actor-lr-1e-3": {"actor_lr": 1e-3},
        "actor-lr-3e-4": {"actor_lr": 3e-4},
        "actor-lr-1e-4": {"actor_lr": 1e-4},
        "actor-lr-1e-3-scale-y-1200": {"actor_lr": 1e-3, "action_scale": NEW_SCALE},
        "networks-128": {"actor_hidden": (128, 128), "critic_hidden": (128, 128)},
        "episodes-200": {"episodes": 200},
    }, (880, 881, 882), "experiments/results/final_quality/authority", choose_by_goal=True),
    "schedule": Study("both learning rates decayed over the budget", {}, {
        "base": {},
        "lr-linear": {"lr_schedule": "linear"},
        "lr-cosine": {"lr_schedule": "cosine"},
        "lr-linear-0.1": {"lr_schedule": "linear", "lr_final": 0.1},
    }, (890, 891, 892), "experiments/results/final_quality/schedule", choose_by_goal=True),
    "caps": Study("the CAPS terms under the slower actor", {}, {
        "base": {},
        "caps-off": {"caps_temporal": 0.0, "caps_spatial": 0.0},
        "caps-off-scale-y-1200": {"caps_temporal": 0.0, "caps_spatial": 0.0, "action_scale": NEW_SCALE},
    }, (890, 891, 892), "experiments/results/final_quality/caps", choose_by_goal=True),
    "sbx-today": Study("sbx's differences on today's preset", {}, {
        "base": {},
        "actor-default-init": {"actor_init": "default"},
        "uniform-warmup": {"warmup_action": "uniform"},
        "target-every-step": {"target_update": "critic-every-step"},
        "reset-diverged": {"reset_diverged": True},
        "sbx-like": SBX,
        "targets-every-step": {"target_update": "every-step"},
        "sbx-like-targets-every-step": {**SBX, "target_update": "every-step"},
        "grad-clip-2": {"max_grad_norm": 2.0},
        "no-grad-clip": {"max_grad_norm": 0.0},
    }, (900, 901, 902), "experiments/results/final_quality/sbx-today", choose_by_goal=True),
    "sbx-exact": Study("sbx's setup as far as auvjax's fields reach", {}, {
        "base": {},
        "critic-loss-half": {"critic_loss": "half"},
        "sbx-exact": SBX_EXACT,
        "sbx-exact-caps": {k: v for k, v in SBX_EXACT.items() if not k.startswith("caps_")},
    }, (910, 911, 912), "experiments/results/final_quality/sbx-exact", choose_by_goal=True),
}


def study_overrides(study: Study, overrides: dict) -> dict:
    """A candidate's changes on top of its study's base."""
    return {**study.base, **overrides}


def flag_text(v) -> str:
    """A value as the text its config flag reads: tuples comma-separated, floats exact."""
    return ",".join(map(flag_text, v)) if isinstance(v, (tuple, list)) else format_value(v, exact=True)


def sweep_command(study: Study, overrides: dict, seeds: list[int], out: Path, overwrite: bool) -> list[str]:
    """The `python -m auvjax.sweep` command line of one candidate."""
    flags = [x for k, v in study_overrides(study, overrides).items()
             for x in ("--" + k.replace("_", "-"), flag_text(v))]
    return [sys.executable, "-m", "auvjax.sweep", "--preset", PRESET, *flags, "--seeds", ",".join(map(str, seeds)),
            "--out", str(out), "--no-plot", "--no-progress", *(["--overwrite"] if overwrite else [])]


def finished(study: Study, folder: Path, overrides: dict, seeds: list[int]) -> bool:
    """Whether `folder` holds the finished sweep of this candidate's resolved config and these seeds. A config.json
    older than a field was trained with that field's default (what the code did before it existed): it is read
    with the defaults filled in, so adding a field does not retrain a study."""
    try:
        sweep, trained = files.read_json(folder / "sweep.json"), load_config(folder, TrainConfig())
    except files.FileFormatError:
        return False
    wanted = config_to_dict(FIELDS.apply(FIELDS.base, study_overrides(study, overrides)))
    return (config_to_dict(trained) == wanted and sweep.get("seeds") == list(seeds)
            and (folder / "members.json").is_file())


def oracle_rates(study: Study, seeds: list[int], rollouts: int) -> dict[int, dict]:
    """Per seed, the oracle's control rate per axis on that seed's validation scenarios (the floor of issue 12)."""
    cfg = FIELDS.apply(FIELDS.base, study.base)
    sim = oracle_sim(eval_sim(cfg.env, cfg.eval_horizon))
    return {s: evaluate(sim, stream_key(s, "validation"), rollouts)["control_rate"] for s in seeds}


def candidate_row(name: str, overrides: dict, members: list[dict], oracle: dict[int, dict]) -> dict:
    """One candidate's validation figures, with LRL's control rate over the oracle's (`oracle`: seed -> rate per
    axis on the same scenarios): per seed and their means over seeds."""
    members = sorted(members, key=lambda m: m["seed"])
    keys = ([f"red_median_{a}" for a in AXES] + [f"LRL_control_rate_{a}" for a in AXES]
            + [f"LRL_saturation_{a}" for a in AXES] + ["LRL_diverged", "LRL_heading_lost", "L_diverged",
                                                         "L_heading_lost", "score", "train_seconds_per_member"])
    per_seed = [{"seed": m["seed"], **{k: m[k] for k in keys},
                 **{f"rate_over_oracle_{a}": m[f"LRL_control_rate_{a}"] / oracle[m["seed"]][a] for a in AXES}}
                for m in members]
    keys += [f"rate_over_oracle_{a}" for a in AXES]
    mean = {k: mean_ci(np.asarray([p[k] for p in per_seed], float))[0] for k in keys}
    return {"name": name, "overrides": {k: json_value(v) for k, v in overrides.items()}, "per_seed": per_seed,
            "mean": mean, "eval_rollouts": members[0]["eval_rollouts"], "eval_stream": members[0]["eval_stream"]}


def goal_standing(row: dict) -> dict:
    """A candidate's `smoothness.goal_check` from the medians over its seeds."""
    median = lambda k: float(np.median([p[k] for p in row["per_seed"]]))
    return goal_check({a: median(f"rate_over_oracle_{a}") for a in AXES},
                      {a: median(f"LRL_saturation_{a}") for a in AXES},
                      {a: median(f"red_median_{a}") for a in ("x", "y")},
                      float(np.median([p["LRL_diverged"] + p["LRL_heading_lost"] for p in row["per_seed"]])))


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
    base = ", ".join(f"{k}={json_value(v)}" for k, v in res["study_base"].items()) or "no field changed"
    lines = report.header(f"Final quality: {res['title']}, after the full budget", res["command"],
                          prov=res.get(report.KEY))
    lines += report.paragraph(
        f"Each candidate's sweep command is in the JSON. The `paper` preset as it was when the study ran ({base}) "
        f"with the change named, trained for the whole budget, development seeds {res['seeds']}; every figure is on "
        f"the VALIDATION stream ({res['eval_rollouts']} rollouts per seed), nothing on test.")
    lines += report.paragraph(
        "`reduction` is the paired median MSE reduction against L (per-rollout ratios, scenarios that diverged under "
        "neither), mean over seeds; `vs base` is its difference to the base, paired by seed (mean, 95% CI over "
        "seeds), in percentage points. `rate / oracle` is LRL's control rate over the oracle's on the same scenarios "
        "and `sat` its compensator's saturation fraction (|a| > 0.99), per axis x / y / psi, means over seeds "
        f"(chatter costs what it buys; the goal asks for at most {GOAL_RATE:g} and {GOAL_SATURATION:g}).")

    def row(r):
        m = r["mean"]
        return [r["name"], ", ".join(f"{k}={v}" for k, v in r["overrides"].items()) or "(preset)",
                " / ".join(pct(m[f"red_median_{a}"]) for a in AXES),
                *("-" if r["name"] == res["base"] else points(r["vs_base"][a]) for a in AXES),
                " / ".join(f"{m[f'rate_over_oracle_{a}']:.2f}" for a in AXES),
                " / ".join(f"{m[f'LRL_saturation_{a}']:.3f}" for a in AXES),
                f"{sum(p['LRL_heading_lost'] for p in r['per_seed'])} / {sum(p['LRL_diverged'] for p in r['per_seed'])}",
                f"{m['train_seconds_per_member']:.0f}"]

    lines += report.table(["candidate", "change", "reduction x / y / psi", "vs base x", "vs base y", "vs base psi",
                           "rate / oracle", "sat", "LRL lost / diverged (all seeds)", "train s per member"],
                          map(row, res["candidates"]))
    if "chosen" in res:
        lines += [""] + report.paragraph(
            f"Choice, by the goal (LRL control rate at most {GOAL_RATE:g}x the oracle's and saturation at most "
            f"{GOAL_SATURATION:g} on every axis, paired median reduction at least {GOAL_REDUCTION:.0%} on x and y; "
            "medians over seeds) and the rule of `experiments/smoothness.py` (all of the goal first, then the "
            "reduction; then the fewest lost rollouts; then the lowest worst-axis rate ratio): "
            f"**{res['chosen']}**. Candidates meeting all of it: "
            + (", ".join(r["name"] for r in res["candidates"] if r["goal"]["feasible"]) or "none") + ".")
    return report.document(lines)


def parse(argv) -> argparse.Namespace:
    """Command-line options."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--study", choices=sorted(STUDIES), default="sbx", help="which study [sbx]")
    p.add_argument("--seeds", type=_seed_list, default=None, metavar="S,S,...",
                   help="development seeds (never the headline's) [sbx: 860-863; authority: 880-882; schedule and "
                        "caps: 890-892]")
    p.add_argument("--candidates", default=None, metavar="NAME,...",
                   help="candidates to train or read, 'base' always among them [all of the study's: "
                        + "; ".join(f"{k}: {','.join(v.candidates)}" for k, v in STUDIES.items()) + "]")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="study folder: one sweep folder per candidate, final_quality.md/.json ["
                        + "; ".join(f"{k}: {v.out}" for k, v in STUDIES.items()) + "]")
    args = p.parse_args(argv)
    study = args.study = STUDIES[args.study]
    args.seeds = list(args.seeds or study.seeds)
    args.out = args.out or study.out
    names = [n for n in (args.candidates or ",".join(study.candidates)).split(",") if n]
    unknown = [n for n in names if n not in study.candidates]
    if unknown:
        p.error(f"argument --candidates: unknown {', '.join(unknown)}; choose from {', '.join(study.candidates)}")
    args.candidates = ["base"] + [n for n in dict.fromkeys(names) if n != "base"]
    return args


def main(argv=None) -> int:
    """Train (or read) every candidate's sweep, then write the paired validation table."""
    args = parse(argv)
    study = args.study
    out = cli.output_dir(PROG, "--out", args.out)
    rows, oracle = [], None
    for name in args.candidates:
        folder, overrides = out / name, study.candidates[name]
        if not finished(study, folder, overrides, args.seeds):
            cmd = sweep_command(study, overrides, args.seeds, folder, overwrite=folder.exists())
            print(f"{name}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
            if subprocess.run(cmd).returncode != 0:
                print(f"{PROG}: error: candidate {name}: the sweep failed (its error is above)", file=sys.stderr)
                return 1
        members = files.read_json(folder / "members.json")
        oracle = oracle or oracle_rates(study, args.seeds, members[0]["eval_rollouts"])
        row = candidate_row(name, overrides, members, oracle)
        row["command"] = " ".join(["python", *sweep_command(study, overrides, args.seeds, folder, False)[1:]])
        rows.append(row)
    for row in rows:
        row["vs_base"] = paired_to_base(row, rows[0])
        if study.choose_by_goal:
            row["goal"] = goal_standing(row)
    res = {"command": command_line(), "environment": environment(), "preset": PRESET, "title": study.title,
           "study_base": {k: json_value(v) for k, v in study.base.items()}, "seeds": args.seeds,
           "stream": "validation", "eval_rollouts": rows[0]["eval_rollouts"], "base": "base",
           "oracle_control_rate": {str(s): r for s, r in oracle.items()}, "candidates": rows}
    if study.choose_by_goal:
        res["chosen"] = max(rows, key=lambda r: goal_score(r["goal"]))["name"]
    with cli.writing(PROG, "--out", out):
        report.write(out / "final_quality.json", res, format_markdown, compact=True)
    print(format_markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
