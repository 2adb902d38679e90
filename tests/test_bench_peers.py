"""experiments/bench_peers.py without training: the hyperparameter mapping, the pairing of the
two libraries, the time-to-quality merge and the one-line errors. None of it needs sbx; the two tests that do are
skipped without the `peers` extra. Each test names the one-line mistake it is there to catch."""
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from auvjax.metrics import PER_AXIS, SCALARS
from auvjax.outcomes import DIVERGED, TRACKED
from auvjax.train import PRESETS, preset_config

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("bench_peers", ROOT / "experiments" / "bench_peers.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("bench_peers", module)
    spec.loader.exec_module(module)
    return module


bp = _load()
setups = sys.modules["peers.setups"]  # the setups and their differences, imported by bench_peers


def test_hyperparameters_follow_the_preset(monkeypatch):
    # catches a hard-coded value (gamma 0.95, batch 256, widths 64x64), the two learning rates swapped, and
    # learning_starts or the budget counted in vector steps instead of transitions (no x num_envs)
    for name, value in (("gamma", 0.9), ("batch_size", 128), ("actor_hidden", (32, 16)), ("warmup_steps", 100),
                        ("xi", 0.01), ("updates_per_step", 3)):
        monkeypatch.setitem(PRESETS["paper"], name, value)
    cfg = bp.bench_config(episodes=3)
    td3 = cfg.td3
    hp = bp.sbx_hyperparameters(cfg)
    k = hp["td3_kwargs"]
    assert (k["gamma"], k["batch_size"], k["tau"], k["gradient_steps"]) == (0.9, 128, 0.01, 3)
    assert hp["policy_kwargs"]["net_arch"] == {"pi": [32, 16], "qf": list(td3.critic_hidden)}
    assert k["learning_rate"] == td3.actor_lr and k["qf_learning_rate"] == td3.critic_lr != td3.actor_lr
    assert k["learning_starts"] == 100 * cfg.num_envs
    assert (k["policy_delay"], k["target_policy_noise"], k["target_noise_clip"], k["buffer_size"]) == \
        (td3.policy_delay, td3.policy_noise, td3.noise_clip, cfg.buffer_size)
    assert hp["action_noise"]["sigma"] == [td3.expl_noise] * 3
    assert hp["total_timesteps"] == 3 * cfg.env.episode_steps * cfg.num_envs
    assert hp["chunk_timesteps"] * bp.NUM_CHECKPOINTS == hp["total_timesteps"]
    assert hp["not_in_sbx"] == {"caps_temporal": td3.caps_temporal, "caps_spatial": td3.caps_spatial,
                                "caps_sigma": td3.caps_sigma}


def test_budget_and_grad_clip_defaults():
    # catches --episodes ignored or the preset's episodes not the default, chunks not NUM_CHECKPOINTS, and
    # --sbx-no-grad-clip not turning the clip off
    preset = preset_config("paper")
    assert bp.bench_config().episodes == preset.episodes and bp.bench_config(2).episodes == 2
    assert bp.bench_config().num_chunks == bp.NUM_CHECKPOINTS == 20
    assert bp.sbx_hyperparameters(preset)["grad_clip_global_norm"] == preset.td3.max_grad_norm > 0
    assert bp.sbx_hyperparameters(preset, grad_clip=False)["grad_clip_global_norm"] is None
    # and --sbx-common-clock recorded only when given (reports made before it pool with today's default runs)
    assert "episode_clock" not in bp.sbx_hyperparameters(preset)
    assert bp.sbx_hyperparameters(preset, common_clock=True)["episode_clock"] == "common"
    sbx_side = lambda clock: {t: b for t, _, b in bp.differences(preset, clock)}["episode resets"]
    assert sbx_side(False) == dict((t, b) for t, _, b in setups.DIFFERENCES)["episode resets"]
    assert sbx_side(True) == setups.COMMON_CLOCK


def test_differences_follow_the_config():
    # catches the differences printed from the static table whatever the config (a preset without the clip or
    # CAPS, with the targets moved every step or with sbx's halved critic loss, would still be reported as it is by
    # default)
    cfg = bp.bench_config()
    assert [t for t, _, _ in bp.differences(cfg)] == [t for t, _, _ in setups.DIFFERENCES]
    plain = cfg.replace(td3=cfg.td3.replace(max_grad_norm=0.0, caps_temporal=0.0, caps_spatial=0.0))
    rows = {t: a for t, a, _ in bp.differences(plain)}
    assert rows["gradient clip"].startswith("none") and rows["CAPS smoothness terms"].startswith("off")
    assert {t: a for t, a, _ in bp.differences(cfg)}["gradient clip"] == dict(
        (t, a) for t, a, _ in setups.DIFFERENCES)["gradient clip"]
    sbx_like = cfg.replace(warmup_action="uniform", reset_diverged=True, td3=cfg.td3.replace(actor_init="default"))
    rows = {t: a for t, a, _ in bp.differences(sbx_like)}
    assert "uniform" in rows["warm-up"] and "flax default" in rows["actor output layer"]
    assert "reset at once" in rows["episode resets"]
    assert {t: a for t, a, _ in bp.differences(cfg)}["warm-up"] == dict((t, a) for t, a, _ in setups.DIFFERENCES)["warm-up"]
    targets = {m: {t: a for t, a, _ in bp.differences(cfg.replace(td3=cfg.td3.replace(target_update=m)))}[
        "target networks"] for m in ("delayed", "critic-every-step", "every-step")}
    assert len(set(targets.values())) == 3 and "(target_update every-step)" in targets["every-step"]
    losses = {m: {t: a for t, a, _ in bp.differences(cfg.replace(td3=cfg.td3.replace(critic_loss=m)))}[
        "critic loss"] for m in ("sum", "half")}
    assert losses["sum"] == dict((t, a) for t, a, _ in setups.DIFFERENCES)["critic loss"] and "0.5 x" in losses["half"]


def _fake_run(mse, diverged):
    """(per_rollout, diverged) with every metric summarize needs; `mse` (3, N) for both MSE fields."""
    n = mse.shape[1]
    per = {name: np.ones((3, n)) for name in PER_AXIS} | {name: np.ones(n) for name in SCALARS}
    per.update(mse=mse, mse_steady=mse, outcome=np.where(diverged, DIVERGED, TRACKED))
    return per, np.asarray(diverged)


def test_final_control_effort_is_each_controllers_own():
    """The final test block carries L's, LRL's and the oracle's control rate and saturation, each its own, over its
    non-diverged rollouts. Catches LRL's effort read off L (or the oracle left out of the comparison), and a
    diverged rollout's runaway rate entering the mean."""
    from auvjax.evaluation import comparison

    def run(rate, diverged):
        per, div = _fake_run(np.ones((3, 4)), np.asarray(diverged))
        per["control_rate"] = np.asarray([rate] * 3, float)
        per["saturation_fraction"] = per["control_rate"] / 100.0
        return per, div

    base, learned, oracle = run([3.0] * 4, [0, 0, 0, 0]), run([2.0, 2.0, 2.0, 1e9], [0, 0, 0, 1]), \
        run([1.0] * 4, [0, 0, 0, 0])
    control = bp._compact(comparison(base, learned, oracle))["control"]
    for name, want in (("L", 3.0), ("LRL", 2.0), ("oracle", 1.0)):
        assert control[name]["control_rate"] == pytest.approx({"x": want, "y": want, "psi": want})
        assert control[name]["saturation_fraction"]["y"] == pytest.approx(want / 100.0)


def test_pair_libraries_ratio_is_auvjax_over_sbx_and_counts_what_it_leaves_out():
    # catches the ratio inverted (sbx / auvjax gives 2, not 0.5) and the left-out scenarios miscounted
    rng = np.random.default_rng(0)
    sbx_mse = rng.uniform(1.0, 2.0, (3, 8))
    sbx = _fake_run(sbx_mse, [False, True, False, True, False, False, False, False])
    auv = _fake_run(0.5 * sbx_mse, [True, False, False, True, False, False, False, False])
    p = bp.pair_libraries(auv, sbx)
    assert p["n"] == 5 and p["excluded"] == 3
    assert p["excluded_by"] == {"auvjax_only": 1, "sbx_only": 1, "both": 1}
    assert p["ratio"]["median"] == pytest.approx({"x": 0.5, "y": 0.5, "psi": 0.5})
    pooled = bp.pool([sbx, sbx])
    assert pooled[0]["mse"].shape == (3, 16) and pooled[1].shape == (16,)


def test_merge_peers_replaces_peers_and_keeps_the_rest():
    # catches an update of the old peers object (its stale keys would stay) and a merge that drops other keys
    existing = {"per_seed": [{"seed": 100}], "summary": {"median_reached_s": 30.0},
                "peers": {"old_library": {"per_seed": []}}}
    merged = bp.merge_peers(existing, {"sbx": {"per_seed": [{"seed": 500}]}})
    assert merged["peers"] == {"sbx": {"per_seed": [{"seed": 500}]}}
    assert merged["per_seed"] == existing["per_seed"] and merged["summary"] == existing["summary"]
    assert "sbx" not in existing["peers"]  # the input is left as it was


def test_peers_block_holds_peer_libraries_only():
    # catches auvjax written into `peers` as if it were a peer, and the per-seed rows without reached_s
    row = {"seed": 500, "reached_s": 12.5, "test_reduction": {"x": 0.9, "y": 0.9, "psi": 0.8},
           "test_reduction_median": {}, "reached_chunk": 3, "reached_vector_steps": 4000, "test_at": "reached",
           "test_outcomes": {}, "train_s": 100.0, "final": {"reduction_of_means": {"x": 0.95}}}
    report = {"libraries": {lib: {"per_seed": [row], "summary": {}} for lib in ("auvjax", "sbx")},
              "versions": {}, "hyperparameters": {"auvjax": {}, "sbx": {}}, "eval_rollouts": {}, "budget": {},
              "command": "c", "outputs": {"json": "x.json"}}
    block = bp.peers_block(report)
    assert list(block) == ["sbx"]
    assert block["sbx"]["per_seed"][0]["reached_s"] == 12.5 and block["sbx"]["per_seed"][0]["seed"] == 500
    assert block["sbx"]["auvjax_same_run"][0]["final_test_reduction"] == {"x": 0.95}


@pytest.fixture
def no_work(monkeypatch):
    """Fail at once if a run gets past its checks (instead of compiling and training for minutes)."""
    def refuse(*args, **kwargs):
        """Stand-in for the first piece of real work."""
        raise AssertionError("the benchmark started work despite a bad input")

    monkeypatch.setattr(bp, "Evaluator", refuse)


@pytest.mark.parametrize("argv, flag", [
    (["--libraries", "auvjax,foo"], "--libraries"),
    (["--eval-rollouts", "64"], "--eval-rollouts"),
    (["--seeds", "1,1"], "--seeds"),
    (["--episodes", "0"], "--episodes"),
    (["--many", "0"], "--many"),
    (["--many", "8", "--sbx-common-clock"], "--many"),
])
def test_bad_flags_exit_2_with_one_line(argv, flag, capsys, no_work):
    # catches a flag parsed without its check (a bad value would start a run) and a traceback instead of one line
    with pytest.raises(SystemExit) as exc:
        bp.main(argv)
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1 and flag in err


@pytest.mark.parametrize("value, says", [
    ("mass=1/2/3", "fixed by the benchmark"),  # an environment field: the libraries would train on two problems
    ("episodes=5", "fixed by the benchmark"),  # the budget
    ("caps_temporal=0,0.1", "one value"),
    ("caps_temporal=-1", "between"),
    ("no_such_field=1", "unknown config field"),
])
def test_bad_auvjax_set_exits_2_with_one_line(value, says, capsys, no_work):
    # catches an override of the environment or the budget let through (the pairing against sbx would compare
    # different problems), a grid passed as one value, and a value outside the field's range
    with pytest.raises(SystemExit) as exc:
        bp.main(["--libraries", "auvjax", "--no-ttq-json", "--auvjax-set", value])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1 and "--auvjax-set" in err and says in err


def test_auvjax_set_trains_a_third_entry_and_leaves_the_ttq_json_alone(tmp_path, monkeypatch):
    # catches the overrides applied to the preset's auvjax (or to sbx's mapping) instead of the variant only, the
    # variant not trained, and a variant run reading (later replacing) the time-to-quality JSON's preset peers
    seen = {}

    def capture(cfgs, libraries, n_validation, n_test):
        """Stand-in for the evaluator: record what the run would train, then stop it."""
        seen.update(cfgs=cfgs, libraries=list(libraries))
        raise RuntimeError("stop")

    monkeypatch.setattr(bp, "Evaluator", capture)
    broken = tmp_path / "ttq.json"
    broken.write_text('{"per_seed": [NaN]}')  # would be one line naming --ttq-json if it were read
    with pytest.raises(RuntimeError, match="stop"):
        bp.main(["--libraries", "auvjax", "--out", str(tmp_path / "b"), "--ttq-json", str(broken),
                 "--auvjax-set", "caps-temporal=0", "--auvjax-set", "actor_hidden=32/32",
                 "--auvjax-set", "reset_diverged=true"])
    cfgs, base = seen["cfgs"], bp.bench_config()
    assert seen["libraries"] == ["auvjax", bp.VARIANT]
    assert cfgs["auvjax"] == cfgs["sbx"] == base
    v = cfgs[bp.VARIANT]
    assert (v.td3.caps_temporal, v.td3.actor_hidden, v.reset_diverged) == (0.0, (32, 32), True)
    assert v.replace(reset_diverged=False, td3=v.td3.replace(caps_temporal=0.1, actor_hidden=(64, 64))) == base
    assert bp.pair_key("auvjax") != bp.pair_key(bp.VARIANT)


def test_sbx_common_clock_leaves_the_ttq_json_alone(tmp_path, monkeypatch):
    # catches a --sbx-common-clock run reading (later replacing) the time-to-quality JSON's peers, which are the
    # benchmark's own sbx on its own clock
    def stop(*_):
        raise RuntimeError("stop")

    monkeypatch.setattr(bp, "Evaluator", stop)
    broken = tmp_path / "ttq.json"
    broken.write_text('{"per_seed": [NaN]}')  # would be one line naming --ttq-json if it were read
    with pytest.raises(RuntimeError, match="stop"):
        bp.main(["--libraries", "auvjax", "--sbx-common-clock", "--out", str(tmp_path / "b"), "--ttq-json",
                 str(broken)])


def test_unusable_outputs_exit_2_before_any_work(tmp_path, capsys, no_work):
    # catches --out or --ttq-json checked only at the end (after hours of training) or not at all
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for argv, flag in ((["--out", str(blocker / "sub" / "bench")], "--out"), (["--out", ""], "--out")):
        with pytest.raises(SystemExit) as exc:
            bp.main(["--libraries", "auvjax", "--no-ttq-json", *argv])
        err = capsys.readouterr().err.strip()
        assert exc.value.code == 2 and len(err.splitlines()) == 1 and flag in err
    broken = tmp_path / "ttq.json"
    broken.write_text('{"per_seed": [NaN]}')
    with pytest.raises(SystemExit) as exc:
        bp.main(["--libraries", "auvjax", "--out", str(tmp_path / "b"), "--ttq-json", str(broken)])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and "--ttq-json" in err and len(err.splitlines()) == 1
    assert broken.read_text() == '{"per_seed": [NaN]}'  # left as it was


def test_differences_are_in_the_docstring():
    # catches a difference added to the output (DIFFERENCES) but not documented in the setups' docstring
    doc = " ".join(setups.__doc__.split()).lower()
    for topic, _, _ in setups.DIFFERENCES:
        assert f"- {topic.lower()}" in doc, topic


@pytest.fixture(scope="module")
def peers():
    """The `peers` extra's packages, imported once (torch alone takes seconds); the tests using it are skipped
    without them (the project's own venv)."""
    return pytest.importorskip("stable_baselines3"), pytest.importorskip("sbx")


def test_sbx_takes_the_mapped_hyperparameters(peers):
    # catches a mapped name sbx ignores or renames (checked against the installed sbx's signatures, not from
    # memory; building a model takes sbx ~60 small compiles, which the smoke run does)
    import inspect

    from sbx.td3.policies import TD3Policy

    hp = bp.sbx_hyperparameters(preset_config("paper"))
    td3_args = inspect.signature(peers[1].TD3.__init__).parameters
    policy_args = inspect.signature(TD3Policy.__init__).parameters
    assert set(hp["td3_kwargs"]) | {"policy_kwargs", "seed", "action_noise", "verbose"} <= set(td3_args)
    assert set(hp["policy_kwargs"]) | {"optimizer_class"} <= set(policy_args)
    assert td3_args["qf_learning_rate"].default is None  # without it sbx would train the critic at the actor's rate


def test_auvjax_update_set_up_as_sbx_is_sbxs_update(peers):
    # The seven fields of auvjax set up as sbx (the README's list) make auvjax's TD3 step sbx's, to float rounding:
    # the same parameters and batches through four critic steps and two delayed actor steps, the targets moved
    # after every critic step, the critic's clip binding (its gradient norm is about 5 here, the clip 1). Target
    # smoothing is off on both sides (policy_noise 0) so that their random streams do not enter. Catches the target
    # actor moved after the actor's step instead of before it, and the actor's delay one critic step off, either of
    # which would make the peer benchmark's "set up as sbx" another algorithm. (The critic loss's scale does not
    # show through a binding clip: test_td3's halved-loss test holds it.)
    import jax
    import jax.numpy as jnp
    from sbx import TD3
    from sbx.common.type_aliases import ReplayBufferSamplesNp

    from auvjax.buffer import Transition
    from auvjax.td3 import td3_init, td3_update

    cfg = bp.bench_config(1)
    cfg = cfg.replace(warmup_action="uniform", reset_diverged=True, td3=cfg.td3.replace(
        actor_init="default", target_update="every-step", caps_temporal=0.0, caps_spatial=0.0, critic_loss="half",
        policy_noise=0.0))
    c, n_upd = cfg.td3, 4
    obs_dim = bp.envlib.obs_dim(cfg.env)
    rng = np.random.default_rng(0)
    rows = n_upd * c.batch_size
    obs = rng.normal(size=(rows, obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, (rows, 3)).astype(np.float32)
    next_obs = (obs + 0.1 * rng.normal(size=obs.shape)).astype(np.float32)
    reward = -np.abs(rng.normal(size=rows)).astype(np.float32)
    done = (rng.uniform(size=rows) < 0.05).astype(np.float32)

    start = td3_init(jax.random.key(3), c, obs_dim, 3)
    agent = start
    for i in range(n_upd):
        rows_i = slice(i * c.batch_size, (i + 1) * c.batch_size)
        batch = Transition(*(jnp.asarray(x[rows_i]) for x in (obs, act, reward, next_obs, done)))
        agent, _ = td3_update(agent, batch, jax.random.key(100 + i), c)

    actor = lambda p: {"params": {"Dense_0": p["params"]["hidden_0"], "Dense_1": p["params"]["hidden_1"],
                                  "Dense_2": p["params"]["out"]}}
    critic = lambda p: {"params": {"VmapContinuousCritic_0": {
        "Dense_0": p["params"]["ensemble"]["hidden_0"], "Dense_1": p["params"]["ensemble"]["hidden_1"],
        "Dense_2": p["params"]["ensemble"]["out"]}}}
    policy = bp.SbxRun(cfg, 0).model.policy
    actor_state = policy.actor_state.replace(params=actor(start.actor_params),
                                             target_params=actor(start.target_actor_params),
                                             opt_state=policy.actor_state.tx.init(actor(start.actor_params)))
    qf_state = policy.qf_state.replace(params=critic(start.critic_params),
                                       target_params=critic(start.target_critic_params),
                                       opt_state=policy.qf_state.tx.init(critic(start.critic_params)))
    data = ReplayBufferSamplesNp(obs, act, next_obs, done, reward, np.full(rows, c.gamma, np.float32))
    # the offset sbx's train() passes on every call with gradient_steps 2: (n_updates + 1) % policy_delay
    qf_state, actor_state, _, _ = TD3._train(c.xi, n_upd, data, c.policy_delay, 1, c.policy_noise, c.noise_clip,
                                             qf_state, actor_state, jax.random.PRNGKey(0))

    def gap(mine, theirs):
        return max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree.leaves(mine), jax.tree.leaves(theirs)))

    moved = {"actor": gap(actor(agent.actor_params), actor(start.actor_params)),
             "critic": gap(critic(agent.critic_params), critic(start.critic_params))}
    assert min(moved.values()) > 1e-4  # both took real steps
    assert gap(critic(agent.critic_params), qf_state.params) < 1e-3 * moved["critic"]
    assert gap(critic(agent.target_critic_params), qf_state.target_params) < 1e-3 * moved["critic"]
    assert gap(actor(agent.actor_params), actor_state.params) < 1e-2 * moved["actor"]
    assert gap(actor(agent.target_actor_params), actor_state.target_params) < 1e-2 * moved["actor"]
