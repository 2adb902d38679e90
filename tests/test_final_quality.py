"""experiments/final_quality.py without training: which sweep folders it reuses, and its pairing by seed."""
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import final_quality as fq  # noqa: E402

from auvjax.config import config_to_dict  # noqa: E402


SBX = fq.STUDIES["sbx"]


def _folder(path: Path, overrides: dict, seeds, study=SBX) -> Path:
    path.mkdir()
    cfg = fq.FIELDS.apply(fq.FIELDS.base, fq.study_overrides(study, overrides))
    (path / "config.json").write_text(json.dumps(config_to_dict(cfg)))
    (path / "sweep.json").write_text(json.dumps({"seeds": list(seeds)}))
    (path / "members.json").write_text("[]")
    return path


def test_a_folder_is_reused_only_for_the_same_resolved_config_and_seeds(tmp_path):
    """Fails if a folder trained with other settings or seeds is read as this candidate's (stale results), or if
    the study's base (the actor on Q1, the preset's default when it ran) is dropped from the comparison: the
    preset's default is now min(Q1, Q2), so a base read off the bare preset would not match its own folder."""
    seeds = [1, 2]
    base = _folder(tmp_path / "base", {}, seeds)
    assert fq.finished(SBX, base, {}, seeds)
    assert not fq.finished(SBX, base, {}, [1, 3])
    assert not fq.finished(SBX, base, {"actor_q": "min"}, seeds)
    cmd = fq.sweep_command(SBX, {}, seeds, base, False)
    assert cmd[cmd.index("--actor-q") + 1] == "q1"
    assert not fq.finished(SBX, tmp_path / "missing", {}, seeds)
    sbx = _folder(tmp_path / "sbx", SBX.candidates["sbx-like"], seeds)
    assert fq.finished(SBX, sbx, SBX.candidates["sbx-like"], seeds) and not fq.finished(SBX, sbx, {}, seeds)
    authority = fq.STUDIES["authority"]  # the same candidate name in another study is another config
    assert not fq.finished(authority, base, {}, seeds)
    older = tmp_path / "older"  # a config.json from before a field existed: trained with the field's default
    older.mkdir()
    for name in ("sweep.json", "members.json"):
        (older / name).write_text((base / name).read_text())
    cfg = json.loads((base / "config.json").read_text())
    del cfg["env"]["prev_action_obs"]
    (older / "config.json").write_text(json.dumps(cfg))
    assert fq.finished(SBX, older, {}, seeds)
    assert not fq.finished(SBX, older, {"prev_action_obs": False}, seeds)


def test_a_tuple_override_reaches_its_flag_as_the_flag_reads_it():
    """Fails if a tuple (the action scale) is written in the sweep grid's a/b/c form, which the config flag
    --action-scale refuses, or if the study's base override is not passed to the sweep."""
    from auvjax.sweep.cli import parse  # the sweep's own parser: what it accepts is what runs
    authority = fq.STUDIES["authority"]
    cmd = fq.sweep_command(authority, authority.candidates["scale-y-1200"], [1], Path("out"), False)
    assert cmd[cmd.index("--action-scale") + 1] == "300.0,1200.0,40.0"
    _, _, base, _ = parse(cmd[3:])
    assert base.env.action_scale == (300.0, 1200.0, 40.0)
    cmd = fq.sweep_command(authority, {}, [1], Path("out"), False)
    assert cmd[cmd.index("--action-scale") + 1] == "300.0,800.0,40.0"


def _members(reds: dict) -> list[dict]:
    keys = ([f"LRL_control_rate_{a}" for a in fq.AXES] + [f"LRL_saturation_{a}" for a in fq.AXES]
            + ["LRL_diverged", "LRL_heading_lost", "L_diverged", "L_heading_lost", "score", "train_seconds_per_member"])
    return [{"seed": s, "eval_rollouts": 4, "eval_stream": "validation", **{k: 0.0 for k in keys},
             **{f"red_median_{a}": r for a in fq.AXES}} for s, r in reds.items()]


def test_differences_to_the_base_are_paired_by_seed():
    """Fails if the candidate's seeds are matched to the base's by position (members listed in another order) or
    the difference is taken the wrong way round."""
    oracle = {s: {a: 1.0 for a in fq.AXES} for s in (1, 2, 3)}
    base = fq.candidate_row("base", {}, _members({1: 0.9, 2: 0.5, 3: 0.7}), oracle)
    other = fq.candidate_row("x", {"actor_q": "min"}, _members({3: 0.8, 1: 0.95, 2: 0.5}), oracle)
    diff = fq.paired_to_base(other, base)["x"]
    assert diff["per_seed"] == pytest.approx([0.05, 0.0, 0.1])
    assert diff["mean"] == pytest.approx(0.05) and diff["ci95"] > 0


def _row(name, ratios, sats, reds, diverged=(0, 0, 0)):
    """A candidate row over seeds 1-3: per seed the psi rate ratio, the y saturation, the x/y reduction, divergences."""
    members = []
    for s, (q, sat, red, div) in enumerate(zip(ratios, sats, reds, diverged), start=1):
        m = _members({s: red})[0]
        m.update({"LRL_control_rate_x": 1.0, "LRL_control_rate_y": 1.0, "LRL_control_rate_psi": q,
                  "LRL_saturation_y": sat, "LRL_diverged": div})
        members.append(m)
    row = fq.candidate_row(name, {}, members, {s: {a: 1.0 for a in fq.AXES} for s in (1, 2, 3)})
    row["goal"] = fq.goal_standing(row)
    return row


def test_the_goal_choice_prefers_meeting_it_then_fewer_lost_then_the_lower_rate():
    """Fails if the choice ranks by the size of the reduction before the goal's bounds, reads one seed instead of
    the median (a single bad seed deciding), counts lost rollouts after the rate, or prefers the higher rate
    ratio."""
    feasible = _row("feasible", (1.5, 1.9, 9.0), (0.01, 0.02, 0.3), (0.92, 0.93, 0.95))  # seed 3 bad: median holds
    better_tracking = _row("tracking", (2.5, 2.5, 2.5), (0.0, 0.0, 0.0), (0.99, 0.99, 0.99))
    assert feasible["goal"]["feasible"] and not better_tracking["goal"]["feasible"]
    pick = lambda *rows: max(rows, key=lambda r: fq.goal_score(r["goal"]))["name"]
    assert pick(better_tracking, feasible) == "feasible"
    lower_rate = _row("lower", (2.2, 2.2, 2.2), (0.1, 0.1, 0.1), (0.95, 0.95, 0.95))
    assert pick(better_tracking, lower_rate) == "lower"
    lossy = _row("lossy", (2.1, 2.1, 2.1), (0.1, 0.1, 0.1), (0.95, 0.95, 0.95), diverged=(5, 5, 0))
    assert pick(lossy, better_tracking) == "tracking"
    poor = _row("poor", (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), (0.80, 0.85, 0.99))  # bounds met, reduction not
    assert pick(poor, better_tracking) == "tracking"
