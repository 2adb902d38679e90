"""The scanned trainer: determinism, bit-exact resume, the CLI end to end, checkpoints and load_policy."""
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import checkpoint, threefry
from auvjax.checkpoint import load_policy
from auvjax.env import observe
from auvjax.programs import cached_jit
from auvjax.td3 import policy_apply
from auvjax.trainer import make_trainer
from auvjax.train import run


@pytest.fixture(scope="module")
def jitted(tiny_cfg):
    """init, chunk and train of the tiny config, compiled once for the module."""
    tr = make_trainer(tiny_cfg)
    return cached_jit(tr.init), cached_jit(tr.chunk), cached_jit(tr.train)


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(threefry.keys_as_data(tree))]


def test_same_seed_same_params_different_seed_different(tiny_cfg, jitted):
    train = jitted[2]
    a, ma = train(jax.random.key(0), tiny_cfg)
    b, mb = train(jax.random.key(0), tiny_cfg)
    c, _ = train(jax.random.key(1), tiny_cfg)
    for x, y in zip(_leaves(a.agent), _leaves(b.agent)):
        np.testing.assert_array_equal(x, y)
    diffs = [not np.array_equal(x, y) for x, y in zip(_leaves(a.agent.actor_params), _leaves(c.agent.actor_params))]
    assert all(diffs)
    assert np.all(np.isfinite(ma["critic_loss"]))


def test_scanned_train_equals_chunk_loop(tiny_cfg, jitted):
    """The scanned train is the chunk loop: the same keys, counters and buffer exactly, the same floats to rounding
    (they are two XLA programs, and the older emitters tests/conftest.py selects round a few of them 1 ulp apart).
    Catches a chunk skipped or run twice, the state or key not carried from one chunk to the next."""
    init, chunk, train = jitted
    full, metrics = train(jax.random.key(3), tiny_cfg)
    state = init(jax.random.key(3), tiny_cfg)
    for i in range(tiny_cfg.num_chunks):
        state, m = chunk(state, tiny_cfg)
        np.testing.assert_allclose(np.asarray(m["reward"]), np.asarray(metrics["reward"][i]), rtol=1e-5)
    for x, y in zip(_leaves(full), _leaves(state)):
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)
        else:
            np.testing.assert_array_equal(x, y)


def test_updates_start_after_warmup_and_buffer_fills(tiny_cfg, jitted):
    state, metrics = jitted[2](jax.random.key(0), tiny_cfg)
    total = tiny_cfg.total_steps
    assert int(state.agent.step) == (total - tiny_cfg.warmup_steps) * tiny_cfg.updates_per_step
    assert int(state.buffer.size) == total * tiny_cfg.num_envs  # nothing diverged in the tiny case
    assert float(jnp.sum(metrics["updates"])) == int(state.agent.step)


def test_save_load_continue_is_bit_exact(tiny_cfg, jitted, tmp_path):
    init, chunk, _ = jitted
    state = init(jax.random.key(5), tiny_cfg)
    state, _ = chunk(state, tiny_cfg)
    checkpoint.save(tmp_path, state, tiny_cfg, include_buffer=True)
    uninterrupted, _ = chunk(state, tiny_cfg)
    template = init(jax.random.key(99), tiny_cfg)
    restored = checkpoint.restore(tmp_path, template)
    assert checkpoint.load_config(tmp_path, type(tiny_cfg)()) == tiny_cfg
    resumed, _ = chunk(restored, tiny_cfg)
    for x, y in zip(_leaves(uninterrupted), _leaves(resumed)):
        np.testing.assert_array_equal(x, y)


def test_run_writes_outputs_and_load_policy_matches(tiny_cfg, tmp_path):
    result = run(tiny_cfg, tmp_path, seed=0, progress=False)
    for name in ("config.json", "metrics.jsonl", "checkpoint.msgpack", "eval.json", "components.png", "errors.png",
                 "forces.png"):
        assert (tmp_path / name).exists(), name
    saved = json.loads((tmp_path / "eval.json").read_text())
    assert set(saved["L"]["mse"]) == {"x", "y", "psi"} and "mse_steady" in saved["LRL"]
    assert saved["reduction"]["mse"]["x"] == pytest.approx(1 - saved["LRL"]["mse"]["x"] / saved["L"]["mse"]["x"])
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == tiny_cfg.num_chunks
    policy = load_policy(tmp_path)
    assert policy.config == tiny_cfg
    obs = np.asarray(jax.random.normal(jax.random.key(0), (64, 11)))
    a = np.asarray(jax.jit(policy.act)(obs))
    assert a.shape == (64, 3) and np.all(np.abs(a) <= 1)
    # the online actor, not the target one (they differ after training; catches load_policy loading the target)
    raw = checkpoint.read_state_dict(tmp_path / checkpoint.CHECKPOINT)["agent"]
    act = jax.jit(policy_apply, static_argnums=0)
    np.testing.assert_array_equal(a, np.asarray(act(tiny_cfg.td3, raw["actor_params"], obs)))
    assert np.max(np.abs(a - np.asarray(act(tiny_cfg.td3, raw["target_actor_params"], obs)))) > 1e-4
    assert result["L"]["num_rollouts"] == tiny_cfg.eval_rollouts
    assert observe(tiny_cfg.env, _measurement()).shape == (11,)


def _measurement():
    from auvjax import closed_loop as cl

    cfg = cl.SimConfig(start="on-reference")
    scen, dstate = cl.draw_scenario(jax.random.key(0), cfg)
    return cl.measure(cfg, scen, cl.initial_state(cfg, scen, dstate), 0.0)


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "auvjax.train", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300)


@pytest.mark.slow
def test_cli_end_to_end(tmp_path):
    out = tmp_path / "run"
    done = _cli("--preset", "tiny", "--out", str(out), "--no-progress", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "paired over" in done.stdout and "outcomes of 4" in done.stdout
    first = (out / "eval.json").read_text()
    result = json.loads(first, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    for ctrl in ("L", "LRL"):  # the machine-read names
        counts = result[ctrl]["outcomes"]
        assert sorted(counts) == ["diverged", "heading_lost", "tracked"] and sum(counts.values()) == 4
        assert all(isinstance(v, int) for v in counts.values())
        assert set(result[ctrl]["mse_median"]) == {"x", "y", "psi"}
    for ctrl in ("L", "LRL", "oracle"):  # control quality beside the floor, machine-read
        assert set(result[ctrl]["control_rate"]) == set(result[ctrl]["saturation_fraction"]) == {"x", "y", "psi"}
    assert all(result[c]["saturation_fraction"][a] == 0.0 for c in ("L", "oracle") for a in ("x", "y", "psi"))
    assert result["oracle"]["control_rate"]["psi"] < result["L"]["control_rate"]["psi"]
    assert result["paired"]["n"] + result["paired"]["excluded"] == 4
    assert set(result["paired"]["reduction_median"]) == {"x", "y", "psi"}
    # reported on the seed's test stream: L's numbers are those of the test key, not the validation key
    from auvjax.evaluation import eval_sim
    from auvjax.rollout import evaluate
    from auvjax.streams import stream_key
    from auvjax.train import preset_config

    cfg = preset_config("tiny")
    sim = eval_sim(cfg.env, cfg.eval_horizon)
    assert result["stream"] == "test"
    test_l = evaluate(sim, stream_key(0, "test"), cfg.eval_rollouts)
    assert result["L"]["mse"] == pytest.approx(test_l["mse"], rel=1e-5)
    assert result["L"]["mse"]["x"] != pytest.approx(evaluate(sim, stream_key(0, "validation"),
                                                             cfg.eval_rollouts)["mse"]["x"], rel=1e-3)


@pytest.mark.parametrize("args, flag", [
    (["--num-envs", "0"], "--num-envs"),
    (["--episodes", "1.5"], "--episodes"),
    (["--actor-lr", "-1"], "--actor-lr"),
    (["--observation", "raw"], "--observation"),
    (["--preset", "nope"], "--preset"),
    (["--num-chunks", "7"], "--num-chunks"),
    (["--resume", "/nonexistent"], "--resume"),
])
def test_cli_bad_flags_exit_2_with_one_line(args, flag, tmp_path, capsys, monkeypatch):
    """The CLI's checks (in this process: they all run before any work) name the flag on one line, exit 2."""
    from auvjax.train import parse

    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as stop:
        parse(args)
    assert stop.value.code == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and flag in lines[0], err


def test_make_train_is_the_scanned_train(tiny_cfg, jitted):
    from auvjax.trainer import make_train

    a, _ = cached_jit(make_train(tiny_cfg), closure=tiny_cfg)(jax.random.key(7))
    b, _ = jitted[2](jax.random.key(7), tiny_cfg)
    c, _ = jitted[2](jax.random.key(8), tiny_cfg)
    # make_train closes over the config, so XLA folds its values as constants: the same computation up to float
    # rounding (~1e-7), not bit for bit; another seed differs by far more
    for x, y, z in zip(_leaves(a.agent.actor_params), _leaves(b.agent.actor_params), _leaves(c.agent.actor_params)):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)
        assert np.max(np.abs(x - z)) > 1e-4


def _stored(state) -> dict:
    """The filled buffer rows (in insertion order: the tiny runs never wrap the ring)."""
    n = int(state.buffer.size)
    return {k: np.asarray(getattr(state.buffer, k))[:n] for k in ("obs", "action", "reward", "next_obs", "terminal")}


def test_stored_terminals_rewards_and_validity(tiny_cfg, jitted):
    """Truncations are stored with terminal 0, divergences with terminal 1 once, frozen transitions never; rewards
    are minus a cost.

    Catches storing terminal = terminated | truncated (time-outs would stop bootstrapping), storing terminal = 0
    (divergence would look harmless), dropping the validity mask (a diverged vehicle's frozen transitions,
    eta and nu unchanged, would enter the buffer) and a flipped reward sign.
    """
    train = jitted[2]
    state, _ = train(jax.random.key(0), tiny_cfg)
    rows = _stored(state)
    assert np.all(rows["terminal"] == 0)
    assert np.all(rows["reward"] <= 0) and np.mean(rows["reward"] < 0) > 0.9
    diverging = tiny_cfg.replace(env=tiny_cfg.env.replace(sim=tiny_cfg.env.sim.replace(err_max=0.7)))
    state, metrics = train(jax.random.key(0), diverging)
    rows = _stored(state)
    n_diverged = int(np.sum(metrics["diverged"]))
    assert 0 < n_diverged < tiny_cfg.num_envs * tiny_cfg.episodes  # a mix of diverged and tracked rollouts
    assert int(np.sum(rows["terminal"])) == n_diverged
    eta_nu = slice(4, 11)  # eta (x, y, cos psi, sin psi) and nu in the paper observation
    frozen = np.all(rows["obs"][:, eta_nu] == rows["next_obs"][:, eta_nu], axis=1)
    assert not np.any(frozen & (rows["terminal"] == 0))  # (the diverging step itself is stored, frozen at its end)
    assert len(rows["reward"]) < tiny_cfg.total_steps * tiny_cfg.num_envs


def test_reset_diverged_replaces_a_diverged_environment_at_once(tiny_cfg, jitted):
    """With reset_diverged a diverged environment starts a fresh scenario on the next step: every vector step then
    stores one valid transition per environment and more rollouts diverge (the fresh ones can diverge again);
    without it a diverged environment stays frozen and stores nothing until the common reset. Catches the reset
    not applied (or applied to the wrong environments: a tracked one would be cut short and its next transition
    would not continue its last one)."""
    diverging = tiny_cfg.replace(env=tiny_cfg.env.replace(sim=tiny_cfg.env.sim.replace(err_max=0.7)))
    frozen_state, frozen = jitted[2](jax.random.key(0), diverging)
    tr = make_trainer(diverging.replace(reset_diverged=True))
    state, metrics = cached_jit(tr.train)(jax.random.key(0), diverging.replace(reset_diverged=True))
    rows = _stored(state)
    assert len(rows["reward"]) == tiny_cfg.total_steps * tiny_cfg.num_envs > len(_stored(frozen_state)["reward"])
    assert int(np.sum(rows["terminal"])) == int(np.sum(metrics["diverged"])) > int(np.sum(frozen["diverged"]))
    # within an environment's slot, a transition continues the last one unless that one terminated (a reset)
    n = tiny_cfg.num_envs
    obs, nxt, term = rows["obs"].reshape(-1, n, rows["obs"].shape[-1]), rows["next_obs"].reshape(-1, n, rows[
        "obs"].shape[-1]), rows["terminal"].reshape(-1, n)
    ep = tiny_cfg.env.episode_steps
    cont = np.all(obs[1:] == nxt[:-1], axis=-1)
    boundary = (np.arange(1, len(obs)) % ep == 0)[:, None]
    assert np.all(cont | boundary | (term[:-1] == 1))
    assert not np.any(cont[term[:-1] == 1])


def test_exploration_noise_on_the_policy_and_in_warmup(tiny_cfg, jitted):
    """With the actor frozen (actor_lr 0), stored actions are the policy plus N(0, expl_noise^2) after warm-up and
    the noise alone during it. Catches exploration turned off (the deterministic policy stored)."""
    cfg = tiny_cfg.replace(td3=tiny_cfg.td3.replace(actor_lr=0.0))
    state, _ = jitted[2](jax.random.key(2), cfg)
    rows = _stored(state)
    policy = np.asarray(jax.jit(policy_apply, static_argnums=0)(cfg.td3, state.agent.actor_params, rows["obs"]))
    warm = cfg.warmup_steps * cfg.num_envs
    noise = cfg.td3.expl_noise
    assert 0.75 * noise < np.std(rows["action"][warm:] - policy[warm:]) < 1.25 * noise
    assert 0.75 * noise < np.std(rows["action"][:warm]) < 1.25 * noise


def test_uniform_warmup_stores_uniform_actions_then_the_policy(tiny_cfg):
    """With warmup_action uniform the warm-up's stored actions are U[-1, 1] per axis (as sbx fills learning_starts);
    after it, the policy plus N(0, expl_noise^2) as before. Catches the flag ignored (the warm-up's noise kept, std
    0.1), a one-sided draw (U[0, 1]) or the uniform actions leaking past the warm-up."""
    cfg = tiny_cfg.replace(warmup_action="uniform", td3=tiny_cfg.td3.replace(actor_lr=0.0))
    state, _ = cached_jit(make_trainer(cfg).train)(jax.random.key(2), cfg)
    rows = _stored(state)
    warm = cfg.warmup_steps * cfg.num_envs
    a = rows["action"][:warm]
    assert np.all(np.abs(a) <= 1.0) and a.min() < -0.8 and a.max() > 0.8
    assert abs(np.std(a) - 1 / np.sqrt(3)) < 0.1 and abs(np.mean(a)) < 0.15  # U[-1, 1]: std 0.577, mean 0
    policy = np.asarray(jax.jit(policy_apply, static_argnums=0)(cfg.td3, state.agent.actor_params, rows["obs"]))
    noise = cfg.td3.expl_noise
    assert 0.75 * noise < np.std(rows["action"][warm:] - policy[warm:]) < 1.25 * noise


def test_L_and_LRL_are_evaluated_on_the_same_scenarios(tiny_cfg, jitted):
    """A compensator that outputs exactly 0 leaves every rollout as it is under L: equal means and a paired median
    reduction of 0. Catches L and LRL evaluated on different keys (other scenarios, other numbers)."""
    from auvjax.evaluation import compare

    params = jitted[0](jax.random.key(0), tiny_cfg).agent.actor_params
    params = jax.tree_util.tree_map_with_path(
        lambda path, x: jnp.zeros_like(x) if "out" in jax.tree_util.keystr(path) else x, params)
    result = compare(tiny_cfg.env, tiny_cfg.td3, params, jax.random.key(11), 8, 2.0)
    for a in ("x", "y", "psi"):
        assert result["LRL"]["mse"][a] == pytest.approx(result["L"]["mse"][a], rel=1e-6)
        assert abs(result["paired"]["reduction_median"][a]) < 1e-6


def test_evaluation_programs_are_kept_per_configuration(tiny_cfg, jitted, monkeypatch):
    """`compare` builds its rollouts once per configuration: again with the same configs it builds none and gives
    the same figures; with the law's gain changed (a traced value the rollout holds as a constant) it builds them
    afresh and gives other figures, and the first config's still come back. Catches a cache keyed on less than the
    whole config (one scenario's program serving another) and one that never hits (a retrace every evaluation)."""
    from auvjax import evaluation

    built = []
    make = evaluation.make_rollout
    monkeypatch.setattr(evaluation, "make_rollout", lambda *a, **k: built.append(a[1]) or make(*a, **k))
    params = jitted[0](jax.random.key(0), tiny_cfg).agent.actor_params
    sim = tiny_cfg.env.sim
    # gains no other test evaluates, so nothing of theirs is kept yet
    env_of = lambda k1: tiny_cfg.env.replace(sim=sim.replace(controller=sim.controller.replace(k1=(k1,) * 3)))
    mse = lambda env: evaluation.compare(env, tiny_cfg.td3, params, jax.random.key(11), 8, 2.0)["L"]["mse"]
    first = mse(env_of(1.25))
    assert built == [8, 8]  # L and LRL
    assert mse(env_of(1.25)) == first and built == [8, 8]
    other = mse(env_of(3.0))
    assert built == [8, 8, 8, 8] and all(other[a] != first[a] for a in ("x", "y", "psi"))
    assert mse(env_of(1.25)) == first and len(built) == 4
    # an observation scale is in the env config, not the simulation's: LRL's program is keyed on it too (catches
    # a learned rollout cached without its configs, which would fly the first config's observations)
    lrl = lambda env: evaluation.compare(env, tiny_cfg.td3, params, jax.random.key(11), 8, 2.0)["LRL"]["mse"]
    rescaled = env_of(1.25).replace(pos_scale=4.0 * tiny_cfg.env.pos_scale)
    assert all(lrl(rescaled)[a] != lrl(env_of(1.25))[a] for a in ("x", "y", "psi"))


def test_learning_rate_schedule_reaches_the_trainer(tiny_cfg, jitted):
    """The trainer feeds the budget's progress to the schedule: linear to lr_final 1 is the constant schedule (to
    rounding: two XLA programs), and linear to 0 takes much smaller actor steps than the constant schedule in the
    last chunk.

    Catches the progress never passed (a schedule stuck at its start), passed backwards, or not normalised by the
    budget (a schedule that ends at its first chunk)."""
    init, chunk, _ = jitted
    linear = tiny_cfg.replace(td3=tiny_cfg.td3.replace(lr_schedule="linear"))
    linear_chunk = cached_jit(make_trainer(linear).chunk)

    def last_chunk_actor_step(step, cfg):
        state = init(jax.random.key(4), cfg)
        for _ in range(cfg.num_chunks - 1):
            state, _ = step(state, cfg)
        before = _leaves(state.agent.actor_params)
        state, _ = step(state, cfg)
        return state, max(np.abs(a - b).max() for a, b in zip(_leaves(state.agent.actor_params), before))

    const_state, const_step = last_chunk_actor_step(chunk, tiny_cfg)
    flat_state, _ = last_chunk_actor_step(linear_chunk, linear.replace(td3=linear.td3.replace(lr_final=1.0)))
    for x, y in zip(_leaves(const_state), _leaves(flat_state)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)
    _, decayed_step = last_chunk_actor_step(linear_chunk, linear)
    assert 0 < decayed_step < 0.5 * const_step
