"""experiments/final_quality.py without training: which sweep folders it reuses, and its pairing by seed."""
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import final_quality as fq  # noqa: E402

from auvjax.config import config_to_dict  # noqa: E402


def _folder(path: Path, overrides: dict, seeds) -> Path:
    path.mkdir()
    cfg = fq.FIELDS.apply(fq.FIELDS.base, fq.study_overrides(overrides))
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
    assert fq.finished(base, {}, seeds)
    assert not fq.finished(base, {}, [1, 3])
    assert not fq.finished(base, {"actor_q": "min"}, seeds)
    cmd = fq.sweep_command({}, seeds, base, False)
    assert cmd[cmd.index("--actor-q") + 1] == "q1"
    assert not fq.finished(tmp_path / "missing", {}, seeds)
    sbx = _folder(tmp_path / "sbx", fq.CANDIDATES["sbx-like"], seeds)
    assert fq.finished(sbx, fq.CANDIDATES["sbx-like"], seeds) and not fq.finished(sbx, {}, seeds)


def _members(reds: dict) -> list[dict]:
    keys = ([f"LRL_control_rate_{a}" for a in fq.AXES] + [f"LRL_saturation_{a}" for a in fq.AXES]
            + ["LRL_diverged", "LRL_heading_lost", "L_diverged", "L_heading_lost", "score", "train_seconds_per_member"])
    return [{"seed": s, "eval_rollouts": 4, "eval_stream": "validation", **{k: 0.0 for k in keys},
             **{f"red_median_{a}": r for a in fq.AXES}} for s, r in reds.items()]


def test_differences_to_the_base_are_paired_by_seed():
    """Fails if the candidate's seeds are matched to the base's by position (members listed in another order) or
    the difference is taken the wrong way round."""
    base = fq.candidate_row("base", {}, _members({1: 0.9, 2: 0.5, 3: 0.7}))
    other = fq.candidate_row("x", {"actor_q": "min"}, _members({3: 0.8, 1: 0.95, 2: 0.5}))
    diff = fq.paired_to_base(other, base)["x"]
    assert diff["per_seed"] == pytest.approx([0.05, 0.0, 0.1])
    assert diff["mean"] == pytest.approx(0.05) and diff["ci95"] > 0
