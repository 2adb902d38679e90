"""Sweeps: a vmapped member equals the member trained alone, sharded == unsharded, expansion, refusals, outputs
(strict JSON, loadable best/), selection on the validation stream and the winner reported on the test stream.

Floating point: a member trained inside the vmapped population is not bit-identical to the same config trained
alone, nor is a 4-device run to a 1-device run. XLA:CPU compiles the batched (or per-device, smaller) program
with different fusion/vectorisation, which moves single TD3 updates by ~1 ulp (even the nominal-law evaluation
rollouts, which involve no training, move by ~1e-7 relative); over the tiny run the final parameters agree to
~1e-7. The tests therefore compare to a tolerance of 1e-5.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from auvjax import checkpoint, config, files, sweep
from auvjax.evaluation import compare
from auvjax.metrics import AXES
from auvjax.outcomes import OUTCOMES
from auvjax.streams import stream_key
from auvjax.train import format_paired
from auvjax.trainer import TrainConfig, make_trainer

ROOT = Path(__file__).resolve().parents[1]
TOL = 1e-5
# tau_max "inf" (the default: no saturation) puts a non-finite value into the spec that sweep.json echoes.
SPEC = {"preset": "tiny", "base": {"tau_max": "inf"}, "grid": {"actor_lr": [1e-3, 5e-3]}, "seeds": 2}


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def _close(a, b, tol=TOL):
    if a is None or b is None:
        return a is None and b is None
    return abs(a - b) <= tol * max(1.0, abs(a), abs(b))


@pytest.fixture(scope="module")
def spec_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("spec") / "sweep.json"
    path.write_text(json.dumps(SPEC))
    return path


@pytest.fixture(scope="module")
def sharded(spec_file, tmp_path_factory):
    """The CLI on the host CPU split into 4 devices, started by the first slow test so it compiles while the other
    tests run."""
    out = tmp_path_factory.mktemp("sharded") / "sweep"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "auvjax.sweep", "--spec", str(spec_file), "--out", str(out),
                             "--no-progress", "--devices", "4"], cwd=out.parent, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    state = {"proc": proc, "out": out, "result": None}

    def wait():
        if state["result"] is None:
            stdout, stderr = proc.communicate(timeout=600)
            state["result"] = (proc.returncode, stdout, stderr)
        return state["result"]

    state["wait"] = wait
    yield state
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


@pytest.fixture(scope="module")
def unsharded(spec_file, tmp_path_factory):
    """The same sweep in this process (one CPU device: conftest splits nothing), outputs written too."""
    spec, members, _, _ = sweep.parse(["--spec", str(spec_file)])
    out = tmp_path_factory.mktemp("unsharded")
    result = sweep.run_sweep(spec, members, out, progress=False, plot=False)
    return spec, members, result, out


def test_grid_and_random_expansion_is_reproducible(tiny_cfg):
    """Mistakes: itertools.product over the wrong order, a random draw from an unseeded generator, a sampled value
    not applied to the member config."""
    spec = sweep.SweepSpec(preset="tiny", grid={"gamma": [0.9, 0.95], "q_weight": [(1.0, 1.0, 1.0), (2.0, 2.0, 1.0)]},
                           random={"critic_lr": sweep.Distribution("loguniform", 1e-4, 1e-2),
                                   "sin_amp": sweep.Distribution("uniform", (50.0, 150.0, 5.0), (200.0, 600.0, 20.0))},
                           num_samples=3, seeds=(0, 1), sample_seed=7)
    members = sweep.expand(spec, tiny_cfg)
    assert len(members) == 2 * 2 * 3 * 2
    assert [m.seed for m in members[:4]] == [0, 1, 0, 1] and members[0].setting == members[1].setting
    q1, q2 = (1.0, 1.0, 1.0), (2.0, 2.0, 1.0)  # grid product, last name fastest; 3 samples x 2 seeds each
    assert [(m.values["gamma"], m.values["q_weight"]) for m in members[::6]] == [(0.9, q1), (0.9, q2), (0.95, q1),
                                                                                 (0.95, q2)]
    again = sweep.expand(spec, tiny_cfg)
    assert [m.values for m in again] == [m.values for m in members] and [m.cfg for m in again] == [m.cfg for m in members]
    other = sweep.expand(sweep.SweepSpec(**{**spec.__dict__, "sample_seed": 8}), tiny_cfg)
    assert [m.values["critic_lr"] for m in other] != [m.values["critic_lr"] for m in members]
    for m in members:
        assert 1e-4 <= m.values["critic_lr"] <= 1e-2 and m.cfg.td3.critic_lr == m.values["critic_lr"]
        amp = m.values["sin_amp"]
        assert 50 <= amp[0] <= 200 and 150 <= amp[1] <= 600 and 5 <= amp[2] <= 20
        assert m.cfg.env.sim.disturbance.sin_amp == amp and m.cfg.env.q_weight == m.values["q_weight"]
        assert m.cfg.td3.actor_hidden == tiny_cfg.td3.actor_hidden
    # The same through the flags: parsing twice gives the same population.
    argv = ["--preset", "tiny", "--grid", "gamma=0.9,0.95", "--random", "xi=uniform:0.001:0.01", "--num-samples",
            "2", "--seeds", "2", "--static-grid", "batch_size=8,16"]
    a, b = sweep.parse(argv)[1], sweep.parse(argv)[1]
    assert [(m.values, m.seed, m.group) for m in a] == [(m.values, m.seed, m.group) for m in b]
    assert len(a) == 2 * 2 * 2 * 2 and len(sweep.programs(a)) == 2
    assert {m.cfg.td3.batch_size for m in a} == {8, 16}


def test_stack_and_unstack_configs(tiny_cfg):
    """Mistake: stacking the static fields too (num_envs would become an array), or unstacking to numpy scalars."""
    cfgs = [tiny_cfg.replace(td3=tiny_cfg.td3.replace(actor_lr=lr)) for lr in (1e-3, 2e-3)]
    stacked = sweep.stack_configs(cfgs)
    assert stacked.td3.actor_lr.shape == (2,) and stacked.num_envs == tiny_cfg.num_envs
    back = sweep.unstack_config(stacked, 1)
    assert type(back.td3.actor_lr) is float and isinstance(back.env.q_weight, tuple)
    assert np.float32(back.td3.actor_lr) == np.float32(2e-3) and back.td3.actor_hidden == (16, 16)
    json.dumps(config.config_to_dict(back))


@pytest.mark.parametrize("argv, words", [
    (["--grid", "batch_size=8,16"], ["--grid", "static", "--static-grid"]),
    (["--random", "num_envs=uniform:2:8"], ["--random", "static"]),
    (["--grid", "actr_lr=1e-3"], ["unknown", "actor_lr"]),
    (["--grid", "actor_lr=2"], ["--grid", "actor_lr"]),
    (["--static-grid", "gamma=0.9"], ["--static-grid", "traced"]),
])
def test_bad_sweeps_exit_2_with_one_line(argv, words, capsys):
    """Mistake: a static field accepted by --grid (it would silently compile one program per value), or a
    traceback instead of the one-line error."""
    with pytest.raises(SystemExit) as exc:
        sweep.main(["--preset", "tiny", "--dry-run", *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("python -m auvjax.sweep: error:"), err
    for w in words:
        assert w in err


def test_memory_estimate_and_refusal(tiny_cfg, capsys):
    """Mistakes: the buffer formula missing the second observation, or the refusal suggesting a program size
    that still does not fit."""
    mem = sweep.member_memory(tiny_cfg)
    assert mem["buffer"] == tiny_cfg.buffer_size * (2 * 11 + 3 + 2) * 4
    assert 0 < mem["state"] < mem["buffer"]
    with pytest.raises(SystemExit) as exc:
        sweep.main(["--preset", "tiny", "--seeds", "4", "--max-memory-gb", "0.0001", "--dry-run", "--devices", "1"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--buffer-size" in err and "0.0001 GB" in err, err
    with pytest.raises(SystemExit) as exc:  # two members would not fit, one would: suggest fewer per program
        sweep.main(["--preset", "tiny", "--seeds", "8", "--max-memory-gb", str(1.5 * mem["total"] / 1e9),
                    "--dry-run", "--devices", "1"])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and "--members-per-program 1 " in err, err


@pytest.mark.slow
@pytest.mark.usefixtures("sharded")
def test_population_member_equals_member_trained_alone(unsharded, tiny_cfg):
    """Mistakes: member i trained with another member's config or seed (a wrong vmap axis), or evaluated on the
    train stream instead of its validation stream."""
    spec, members, result, _ = unsharded
    assert len(result.rows) == 4 and [r["member"] for r in result.rows] == [0, 1, 2, 3]
    m = members[3]
    assert m.values == {"actor_lr": 5e-3} and m.seed == 1 and m.cfg == tiny_cfg.replace(
        td3=tiny_cfg.td3.replace(actor_lr=5e-3))
    tr = make_trainer(m.cfg)
    state = jax.jit(tr.init)(stream_key(m.seed, "train"), m.cfg)
    chunk = jax.jit(tr.chunk)
    for _ in range(m.cfg.num_chunks):
        state, _ = chunk(state, m.cfg)
    for x, y in zip(_leaves(state.agent.actor_params), _leaves(result.actors[3])):
        np.testing.assert_allclose(y, x, rtol=TOL, atol=TOL)
    # The vmapped member evaluation equals evaluation.compare on the member's own config and validation key,
    # and its row carries those numbers: outcome counts, paired count and medians, the score of --select mse.
    ref = compare(m.cfg.env, m.cfg.td3, state.agent.actor_params, stream_key(m.seed, "validation"),
                  m.cfg.eval_rollouts, m.cfg.eval_horizon)
    got, row = result.evals[3], result.rows[3]
    assert got["stream"] == row["eval_stream"] == "validation"
    for ctrl in ("L", "LRL"):
        assert got[ctrl]["outcomes"] == ref[ctrl]["outcomes"]
        assert [row[f"{ctrl}_{o}"] for o in OUTCOMES] == [ref[ctrl]["outcomes"][o] for o in OUTCOMES]
        for name in ("mse", "mse_steady"):
            for a in AXES:
                assert _close(got[ctrl][name][a], ref[ctrl][name][a]), (ctrl, name, a)
    assert row["paired_n"] == ref["paired"]["n"]
    for a in AXES:
        assert _close(row[f"red_median_{a}"], ref["paired"]["reduction_median"][a]), a
        assert _close(row[f"red_median_steady_{a}"], ref["paired"]["steady"]["reduction_median"][a]), a
        assert _close(row[f"LRL_control_rate_{a}"], ref["LRL"]["control_rate"][a]), a
        assert _close(row[f"LRL_saturation_{a}"], ref["LRL"]["saturation_fraction"][a]), a
    assert _close(row["score"], float(np.mean([ref["paired"]["reduction_median"][a] for a in AXES])))
    # Every row: each controller's outcome counts cover all its rollouts, diverged ones included.
    for r in result.rows:
        for ctrl in ("L", "LRL"):
            assert sum(r[f"{ctrl}_{o}"] for o in OUTCOMES) == r["eval_rollouts"] == m.cfg.eval_rollouts, (r, ctrl)


@pytest.mark.slow
def test_sharded_4_devices_equals_unsharded(sharded, unsharded):
    """Mistakes: --devices ignored (the run on 1 device), padding members leaking into the outputs, or the shards
    put in the wrong order (members swapped)."""
    code, stdout, stderr = sharded["wait"]()
    assert code == 0, stderr
    assert "on 4 device(s)" in stderr
    _, _, result, _ = unsharded
    rows = json.loads((sharded["out"] / "members.json").read_text())
    assert len(rows) == 4  # no padding members in the outputs
    for got, ref in zip(rows, result.rows):
        assert (got["member"], got["seed"], got["actor_lr"]) == (ref["member"], ref["seed"], ref["actor_lr"])
        for k, v in ref.items():
            if k.startswith(("L_", "LRL_", "red_")) or k in ("score", "train_reward"):
                assert _close(got[k], v), (k, got[k], v)
    actors = serialization.msgpack_restore((sharded["out"] / "actors.msgpack").read_bytes())
    for i in range(4):
        for x, y in zip(_leaves(actors[str(i)]), _leaves(result.actors[i])):
            np.testing.assert_allclose(x, y, rtol=TOL, atol=TOL)


@pytest.mark.slow
def test_cli_writes_outputs_and_loadable_best_config(sharded, unsharded):
    """Mistakes: best/ saved from another member than the best, a missing output, curves.jsonl with padding
    members, best/ written without the run.json that train --resume needs."""
    code, stdout, stderr = sharded["wait"]()
    assert code == 0, stderr
    out = sharded["out"]
    for name in sweep.OUTPUTS:
        assert (out / name).exists(), name
    csv_lines = (out / "members.csv").read_text().splitlines()
    assert len(csv_lines) == 5 and csv_lines[0].startswith("member,setting,group,seed,actor_lr,score")
    curves = [json.loads(line) for line in (out / "curves.jsonl").read_text().splitlines()]
    assert len(curves) == 4 * 2 and {c["member"] for c in curves} == {0, 1, 2, 3}
    assert {"reward", "critic_loss", "mse_x", "chunk", "vector_steps"} <= set(curves[0])
    _, members, result, _ = unsharded
    best = json.loads((out / "members.json").read_text())[result.best["member"]]
    assert "best member" in stdout and f"best member {best['member']} " in stdout
    assert checkpoint.load_run(out / "best") == {"seed": best["seed"], "save_buffer": False}
    cfg = checkpoint.load_config(out, TrainConfig())
    assert cfg == members[best["member"]].cfg
    assert json.loads((out / "best_config.json").read_text()) == json.loads((out / "config.json").read_text())
    policy = checkpoint.load_policy(out / "best")
    assert policy.config == cfg
    actors = serialization.msgpack_restore((out / "actors.msgpack").read_bytes())
    for x, y in zip(_leaves(policy.actor_params), _leaves(actors[str(best["member"])])):
        np.testing.assert_array_equal(x, y)
    a = jax.jit(policy.act)(jnp.zeros((2, 11)))
    assert a.shape == (2, 3)


def _result(red, med, med_steady, l_div=0, lrl_div=0):
    """A minimal evaluation: unpaired reduction `red`, paired medians `med` (whole) and `med_steady` per axis."""
    per = lambda v: dict(zip(AXES, v))
    ctrl = lambda d: {"mse": per((1.0,) * 3), "mse_steady": per((1.0,) * 3), "num_rollouts": 4,
                      "control_rate": per((100.0,) * 3), "saturation_fraction": per((0.0,) * 3),
                      "outcomes": {"tracked": 4 - d, "heading_lost": 0, "diverged": d}}
    return {"L": ctrl(l_div), "LRL": ctrl(lrl_div), "stream": "validation",
            "reduction": {"mse": per(red), "mse_steady": per(red)},
            "paired": {"n": 4 - max(l_div, lrl_div), "reduction_median": per(med),
                       "steady": {"reduction_median": per(med_steady)}}}


def test_selection_scores_paired_medians_after_fewest_extra_divergences(tiny_cfg):
    """Mistakes: scoring by the unpaired reduction, or ranking by score before the extra LRL divergences."""
    res = _result(red=(0.9, 0.9, 0.9), med=(0.1, 0.2, 0.3), med_steady=(0.4, 0.5, None))
    assert sweep.score(res, "mse") == pytest.approx(0.2)  # the paired medians, not the unpaired reduction
    assert sweep.score(res, "steady") is None  # steady medians; an undefined axis leaves the score undefined
    train = {"train_reward": 0.0}
    m = lambda i, setting: sweep.Member(i, setting, 0, i, {}, tiny_cfg)
    rows = [sweep.member_row(m(0, 0), _result((0.0,) * 3, (0.5,) * 3, (0.5,) * 3, 0, 1), train, "mse"),
            sweep.member_row(m(1, 1), _result((0.9,) * 3, (0.1,) * 3, (0.1,) * 3), train, "mse"),
            sweep.member_row(m(2, 2), _result((0.0,) * 3, (0.3,) * 3, (0.3,) * 3), train, "mse")]
    assert [r["L_diverged"] + r["LRL_diverged"] for r in rows] == [1, 0, 0]
    best, ranked = sweep.select_best(rows)
    # member 0 scores highest but its LRL diverged once more than L; member 1 has the best unpaired reduction
    assert best["member"] == 2 and [s["setting"] for s in ranked] == [2, 1, 0]


@pytest.mark.slow
def test_reported_winner_numbers_come_from_the_test_stream(unsharded):
    """Mistake: the winner reported on the validation stream it was chosen on (the numbers would flatter it)."""
    spec, members, result, out = unsharded
    b = result.best
    m = members[b["member"]]
    ref = compare(m.cfg.env, m.cfg.td3, result.actors[b["member"]], stream_key(m.seed, "test"), m.cfg.eval_rollouts,
                  m.cfg.eval_horizon)
    saved = json.loads((out / "best" / "eval.json").read_text())
    assert (saved["stream"], saved["member"], saved["seed"]) == ("test", b["member"], m.seed)
    assert result.best_test["stream"] == "test"
    for got in (saved, result.best_test):
        assert got["paired"]["n"] == ref["paired"]["n"]
        for ctrl in ("L", "LRL"):
            assert got[ctrl]["outcomes"] == ref[ctrl]["outcomes"]
            for a in AXES:
                assert _close(got[ctrl]["mse"][a], ref[ctrl]["mse"][a]), (ctrl, a)
        for a in AXES:
            assert _close(got["paired"]["reduction_median"][a], ref["paired"]["reduction_median"][a]), a
    # Not the validation numbers the winner was chosen on (other scenarios: even the nominal law L differs).
    val = json.loads((out / "members.json").read_text())[b["member"]]["eval"]
    assert val["stream"] == "validation" and val == json.loads(files.dumps(result.evals[b["member"]]))
    assert not any(_close(saved["L"]["mse"][a], val["L"]["mse"][a]) for a in AXES)
    sweep_json = json.loads((out / "sweep.json").read_text())
    assert (sweep_json["select_stream"], sweep_json["report_stream"]) == ("validation", "test")
    text = sweep.format_summary(result, members)
    assert "ranked on the validation stream" in text and format_paired(ref["paired"]) in text
    assert format_paired(val["paired"]) not in text


def _strict(text: str):
    """json.loads that refuses NaN and Infinity (a strict parser)."""
    def refuse(name):
        raise ValueError(f"non-finite constant {name}")
    return json.loads(text, parse_constant=refuse)


@pytest.mark.slow
def test_every_json_output_is_strict(sharded):
    """Mistakes: a json.dumps without allow_nan=False (NaN steady metrics of the tiny preset, the spec's
    tau_max=inf would be written as NaN / Infinity), or a file written around auvjax.files."""
    code, _, stderr = sharded["wait"]()
    assert code == 0, stderr
    out = sharded["out"]
    names = [p for p in out.rglob("*.json")] + [out / "curves.jsonl"]
    assert {p.name for p in names} >= {"members.json", "settings.json", "sweep.json", "eval.json", "config.json",
                                       "run.json", "best_config.json", "curves.jsonl"}
    for path in names:
        for line in ([path.read_text()] if path.suffix == ".json" else path.read_text().splitlines()):
            _strict(line)  # raises on NaN / Infinity
    spec = _strict((out / "sweep.json").read_text())
    assert spec["base"]["tau_max"] == ["inf", "inf", "inf"]  # as config.json writes it: readable as a spec again
    rows = _strict((out / "members.json").read_text())
    assert any(r["red_median_steady_x"] is None for r in rows)  # the tiny preset has no steady window: null
    assert not list(out.glob(".*.tmp"))  # no temporary file of an atomic write left behind


@pytest.mark.slow
def test_settings_outputs_and_summary_show_the_confidence_intervals(sharded):
    """Mistakes: settings.csv/json computed over members instead of settings, a CI over seeds of the wrong
    setting, or the printed summary dropping the CI and the indistinguishable mark."""
    code, stdout, stderr = sharded["wait"]()
    assert code == 0, stderr
    out = sharded["out"]
    members = _strict((out / "members.json").read_text())
    settings = _strict((out / "settings.json").read_text())
    assert [s["rank"] for s in settings] == [1, 2] and sorted(s["setting"] for s in settings) == [0, 1]
    for s in settings:
        scores = [m["score"] for m in members if m["setting"] == s["setting"]]
        assert s["seeds"] == [0, 1] and s["actor_lr"] == members[s["members"][0]]["actor_lr"]
        assert _close(s["score_mean"], float(np.mean(scores)))
        half = 12.706204736174707 * np.std(scores, ddof=1) / np.sqrt(2)  # t(0.975, 1 dof)
        assert _close(s["score_ci95"], half) and _close(s["score_low"], s["score_mean"] - half)
        assert all(m["setting_rank"] == s["rank"] for m in members if m["setting"] == s["setting"])
    csv_rows = (out / "settings.csv").read_text().splitlines()
    assert len(csv_rows) == 3 and "indistinguishable_from_best" in csv_rows[0].split(",")
    ranking = _strict((out / "sweep.json").read_text())["ranking"]
    assert ranking["best_setting"] == settings[0]["setting"] and ranking["stream"] == "validation"
    assert ("95% CI" in stdout and "cannot be told apart" in stdout
            and f"[{100 * settings[0]['score_low']:+.1f}, {100 * settings[0]['score_high']:+.1f}]" in stdout)
