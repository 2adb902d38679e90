"""python -m auvjax.export (the `export` extra): onnxruntime's actions equal the JAX actor's on 10,000 observations
from rollouts for the paper and paths presets, the metadata and the observation layout are right entry by entry,
and a broken run folder is one line and exit 2. Skipped without onnx and onnxruntime. The actors are the presets'
shapes, initialised and then redrawn at unit gain (not trained: export reads the checkpoint's actor parameters
whatever their values, and an untrained actor's near-zero output layer would make the comparison trivial). Each
test names the one-line mistake it is there to catch."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
onnxruntime = pytest.importorskip("onnxruntime")

from auvjax import checkpoint, load_policy  # noqa: E402
from auvjax import env as envlib  # noqa: E402
from auvjax import export  # noqa: E402
from auvjax.files import FileFormatError  # noqa: E402
from auvjax.programs import cached_jit  # noqa: E402
from auvjax.streams import stream_key  # noqa: E402
from auvjax.train import preset_config  # noqa: E402
from auvjax.trainer import make_trainer  # noqa: E402

SEED = 3


def _run(tmp_path_factory, preset, gain=1.0):
    """A run folder of `preset` whose actor has the preset's shapes, with weights at `gain` (unit by default)."""
    cfg = preset_config(preset)
    state = cached_jit(make_trainer(cfg).init)(stream_key(SEED, "train"), cfg)  # (eager init: 2.5x the time)
    rng = np.random.default_rng(1)
    redraw = lambda x: jnp.asarray(rng.normal(size=x.shape) * gain / np.sqrt(x.shape[0] if x.ndim == 2 else 10),
                                   x.dtype)
    state = state.replace(agent=state.agent.replace(actor_params=jax.tree.map(redraw, state.agent.actor_params)))
    out = tmp_path_factory.mktemp(preset)
    checkpoint.save(out, state, cfg, include_buffer=False, seed=SEED)
    return out, cfg


def _roll(env_cfg, num_envs, steps, key):
    """num_envs x steps observations of rollouts of the environment under the nominal law plus a random
    compensation, and the last step's measurements."""
    v_reset = jax.vmap(envlib.reset, in_axes=(0, None))
    v_step = jax.vmap(envlib.step, in_axes=(0, 0, 0, None))
    k_reset, k_run = jax.random.split(key)
    obs, state = v_reset(jax.random.split(k_reset, num_envs), env_cfg)

    def one(carry, k):
        obs, state = carry
        k_act, k_env = jax.random.split(k)
        a = jax.random.uniform(k_act, (num_envs, 3), obs.dtype, -0.5, 0.5)
        obs, state, *_ = v_step(jax.random.split(k_env, num_envs), state, a, env_cfg)
        return (obs, state), obs

    (_, state), trace = jax.lax.scan(one, (obs, state), jax.random.split(k_run, steps))
    return trace.reshape(-1, trace.shape[-1]), state.meas


_rolled = cached_jit(_roll, static_argnums=(0, 1, 2))  # one program per preset, loaded in a later run


def _observations(cfg, num_envs=100, steps=100):
    """`_roll`'s observations of `cfg`'s environment, with the measurement of the last step's first rollout."""
    obs, meas = _rolled(cfg.env, num_envs, steps, jax.random.key(0))
    return np.asarray(obs), jax.tree.map(lambda x: np.asarray(x)[0], meas)


@pytest.fixture(scope="module", params=["paper", "paths"])
def exported(request, tmp_path_factory):
    """(run folder, config, model path, rollout observations, one measurement) of each preset."""
    run, cfg = _run(tmp_path_factory, request.param)
    model = run / "policy.onnx"
    assert export.main([str(run), "--out", str(model)]) == 0
    return run, cfg, model, *_observations(cfg)


def test_onnxruntime_equals_the_jax_policy_on_rollout_observations(exported):
    # catches a layer's kernel transposed or its bias dropped, relu and tanh swapped, the action scale left out of
    # tau_extra or applied per axis in another order, and hidden layers taken in another order
    run, cfg, model, obs, _ = exported
    assert obs.shape == (10_000, envlib.obs_dim(cfg.env)) and np.isfinite(obs).all()
    session = onnxruntime.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    action, tau_extra = session.run(["action", "tau_extra"], {"obs": obs})
    expected = np.asarray(jax.jit(load_policy(run).act)(obs))
    assert np.abs(expected).max() > 0.5  # the comparison is not between two near-zero outputs
    np.testing.assert_allclose(action, expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(tau_extra, expected * np.asarray(cfg.env.action_scale, np.float32), rtol=1e-5,
                               atol=1e-3)


def test_metadata_names_the_preset_seed_and_layout(exported):
    # catches the preset or the seed written from the wrong place (another preset's name, the export's own seed),
    # and a layout of another length than the observation
    run, cfg, model, _, _ = exported
    props = {p.key: p.value for p in onnx.load(str(model)).metadata_props}
    preset = export.preset_of(cfg)
    assert preset is not None and preset_config(preset) == cfg and run.name.startswith(preset)
    assert props["preset"] == preset and json.loads(props["training_seed"]) == SEED
    layout = json.loads(props["observation_layout"])
    assert [e["index"] for e in layout] == list(range(envlib.obs_dim(cfg.env)))
    assert json.loads(props["action_scale"]) == list(cfg.env.action_scale) and "commit" in props


def test_observation_layout_names_each_entry(exported):
    # obs[i] x scale_i is the named quantity, computed here from the measurement without auvjax.env. Catches two
    # parts of the layout in another order than observe's, a scale of the wrong axis (psi's err_scale / 5), and
    # sin and cos swapped
    _, cfg, _, _, meas = exported
    obs = np.asarray(envlib.observe(cfg.env, jax.tree.map(jnp.asarray, meas)))
    c, s = np.cos(meas.eta[2]), np.sin(meas.eta[2])
    body = lambda v: np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])
    q = {"x_d": meas.eta_d[0], "y_d": meas.eta_d[1], "sin(psi_d)": np.sin(meas.eta_d[2]),
         "cos(psi_d)": np.cos(meas.eta_d[2]), "x": meas.eta[0], "y": meas.eta[1], "sin(psi)": s, "cos(psi)": c}
    q.update(zip(("u", "v", "r"), meas.nu))
    q.update(zip(("u - u_c", "v - v_c", "r - r_c"), meas.nu - meas.trk.nu_c))
    vectors = {"e": meas.trk.e, "z": meas.z, "eta_d_dot": meas.eta_d_dot, "eta_d_ddot": meas.eta_d_ddot,
               "tau_nominal": meas.tau_nominal, "tau_extra_prev": meas.tau_extra_prev, "d_hat": meas.d_hat}
    for name, vec in vectors.items():
        if vec is not None:
            for a, plain, rotated in zip(("x", "y", "psi"), vec, body(vec)):
                q[f"{name}_{a}"], q[f"{name}_{a} (body)"] = plain, rotated
    layout = export.observation_layout(cfg.env)
    named = np.array([q[e["name"]] for e in layout])
    np.testing.assert_allclose(obs * np.array([e["scale"] for e in layout]), named, rtol=1e-5, atol=1e-5)


def _fails(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        export.main(argv)
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1, err
    return err


def test_broken_run_folders_are_one_line_and_exit_2(tmp_path_factory, tmp_path, capsys):
    # catches a corrupt checkpoint, a config whose actor does not fit the checkpoint, or a non-finite actor
    # exported anyway (a model of the wrong shapes or of NaNs, or a traceback), and a missing folder not named
    import shutil

    run, cfg = _run(tmp_path_factory, "tiny")
    assert export.main([str(run), "--out", str(tmp_path / "tiny.onnx")]) == 0  # the intact folder exports
    out = str(tmp_path / "p.onnx")
    assert "is not a run folder" in _fails([str(tmp_path / "none"), "--out", out], capsys)
    corrupt = tmp_path / "corrupt"
    shutil.copytree(run, corrupt)
    data = bytearray((corrupt / checkpoint.CHECKPOINT).read_bytes())
    data[-10] ^= 0xFF
    (corrupt / checkpoint.CHECKPOINT).write_bytes(bytes(data))
    assert "checksum mismatch" in _fails([str(corrupt), "--out", out], capsys)
    mismatched = tmp_path / "mismatched"
    shutil.copytree(run, mismatched)
    config = json.loads((mismatched / checkpoint.CONFIG).read_text())
    config["td3"]["actor_hidden"] = [32, 16]
    (mismatched / checkpoint.CONFIG).write_text(json.dumps(config))
    err = _fails([str(mismatched), "--out", out], capsys)
    assert "argument RUN" in err and "-> 32" in err
    diverged, _ = _run(tmp_path_factory, "tiny", gain=float("nan"))  # a run whose training went non-finite
    assert "non-finite" in _fails([str(diverged), "--out", out], capsys)
    assert not (tmp_path / "p.onnx").exists()


def test_a_run_with_an_observation_history_is_refused_in_one_line(tmp_path, capsys):
    """An ONNX model takes one observation: a run whose actor sees a window (obs_history 2) is refused in one line
    with exit 2, as load_policy(memoryless=True) refuses it for the tools that call the compensator one measurement
    at a time; plain load_policy gives the window-carrying compensator. Catches a model of the window's width
    exported (its consumer would feed one sample's observation)."""
    from auvjax.rollout import Stateful

    cfg = preset_config("tiny")
    cfg = cfg.replace(env=cfg.env.replace(observation="extended", obs_history=2))
    state = cached_jit(make_trainer(cfg).init)(stream_key(SEED, "train"), cfg)  # (eager init: 2.5x the time)
    run = tmp_path / "history"
    run.mkdir()
    checkpoint.save(run, state, cfg, include_buffer=False, seed=SEED)
    assert "obs_history 2" in _fails([str(run), "--out", str(tmp_path / "p.onnx")], capsys)
    assert not (tmp_path / "p.onnx").exists()
    with pytest.raises(FileFormatError, match="obs_history 2"):
        load_policy(run, memoryless=True)
    assert isinstance(load_policy(run).compensator, Stateful)
