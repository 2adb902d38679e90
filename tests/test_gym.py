"""auvjax.gym (the `gym` extra): Gymnasium's API checker on the single env, the vector env's transitions against
auvjax.env's bit for bit, same-step autoreset and what a buffer stores, the common clock, the SB3 adapter's infos
and the one-line errors. Skipped without gymnasium. Each test names the one-line mistake it is there to catch."""
import warnings

import jax
import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")
from gymnasium.utils.env_checker import check_env  # noqa: E402

from auvjax import env as envlib  # noqa: E402
from auvjax import gym as ag  # noqa: E402
from auvjax.programs import cached_jit  # noqa: E402
from auvjax.streams import stream_key  # noqa: E402
from auvjax.train import PRESETS, preset_config  # noqa: E402

N = 3


def _tiny_env(**sim):
    env = preset_config("tiny").env
    return env.replace(sim=env.sim.replace(**sim))


@cached_jit
def _v_reset(keys, env_cfg):
    """auvjax.env's reset of each environment."""
    return jax.vmap(envlib.reset, in_axes=(0, None))(keys, env_cfg)


@cached_jit
def _v_step(keys, state, action, env_cfg):
    """auvjax.env's step of each environment."""
    return jax.vmap(envlib.step, in_axes=(0, 0, 0, None))(keys, state, action, env_cfg)


def _raw(env_cfg, seed, actions):
    """auvjax.env's own batched reset and steps, keys split as the vector env splits them (no autoreset)."""
    key, k = jax.random.split(stream_key(seed, "train"))
    obs, state = _v_reset(jax.random.split(k, N), env_cfg)
    out = [np.asarray(obs)]
    for a in actions:
        key, k = jax.random.split(key)
        obs, state, reward, terminated, truncated, _ = _v_step(jax.random.split(k, N), state, a, env_cfg)
        out.append(tuple(np.asarray(x) for x in (obs, reward, terminated, truncated)))
    return out, key


def test_check_env_passes_on_the_single_env():
    # catches reset not seeding through super().reset(seed=...) (the checker's determinism test), an unbounded
    # observation space (its warning), and a render that returns no frame
    env = gymnasium.make("auvjax/Paper-v0", config=_tiny_env(horizon=0.3), render_mode="rgb_array").unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env)
    env.reset(seed=0)
    env.step(np.zeros(3, np.float32))
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8 and frame.std() > 0


def test_vector_transitions_equal_auvjax_env_bit_for_bit():
    # catches the vector step's keys split in another order (or not split per environment), the action cast to
    # another dtype, and the reward or the observation taken from another environment than auvjax.env's. With
    # sensor noise, so that each step draws from its key.
    env_cfg = ag.env_config(config=_tiny_env(horizon=0.5), sensor_noise=True, eta_white=(0.05, 0.05, 0.01),
                            nu_white=(0.01, 0.01, 0.002))  # 5 steps: four transitions before the time limit
    actions = np.random.default_rng(0).uniform(-1, 1, (4, N, 3)).astype(np.float32)
    raw, _ = _raw(env_cfg, 7, actions)
    venv = ag.AuvVectorEnv(N, config=env_cfg)
    obs, info = venv.reset(seed=7)
    assert obs.dtype == np.float32 and np.array_equal(obs, raw[0]) and info == {}
    assert venv.observation_space.shape == (N, envlib.obs_dim(env_cfg)) and venv.action_space.shape == (N, 3)
    for a, (r_obs, r_reward, r_term, r_trunc) in zip(actions, raw[1:]):
        obs, reward, terminated, truncated, infos = venv.step(a)
        assert np.array_equal(obs, r_obs) and np.array_equal(reward, r_reward)
        assert np.array_equal(terminated, r_term) and np.array_equal(truncated, r_trunc) and "final_obs" not in infos


def test_autoreset_keeps_the_final_observation_and_a_truncation_bootstraps():
    # What auvjax's trainer stores (reset_diverged): next_obs the step's own observation, terminal the divergence
    # only. Catches final_obs taken after the reset, a finished environment not reset in the same step,
    # stored_transitions storing the new episode's first observation, and a truncation stored as terminal.
    env_cfg = _tiny_env(horizon=0.3)  # 3 steps
    zeros = np.zeros((3, N, 3), np.float32)
    raw, key = _raw(env_cfg, 1, zeros)
    venv = ag.AuvVectorEnv(N, config=env_cfg)
    venv.reset(seed=1)
    for a in zeros:
        obs, reward, terminated, truncated, infos = venv.step(a)
    assert truncated.all() and not terminated.any() and infos["_final_obs"].all()
    assert all(np.array_equal(f, o) for f, o in zip(infos["final_obs"], raw[-1][0]))
    fresh = _v_reset(jax.random.split(jax.random.split(key)[1], N), env_cfg)[0]
    # the reset runs inside the step's program, which may round apart from a reset of its own (the tests' fast XLA
    # flags do, by 1e-8); the step itself is bit for bit
    np.testing.assert_allclose(obs, np.asarray(fresh), rtol=1e-6, atol=1e-6)
    assert np.asarray(venv.state.k).tolist() == [0] * N
    next_obs, terminal = ag.stored_transitions(obs, terminated, truncated, infos)
    assert np.array_equal(next_obs, raw[-1][0]) and terminal.tolist() == [0.0] * N

    diverging = ag.AuvVectorEnv(N, config=_tiny_env(horizon=0.3, err_max=1e-6))  # every start is past the bound
    diverging.reset(seed=1)
    obs, reward, terminated, truncated, infos = diverging.step(zeros[0])
    assert terminated.all() and not truncated.any() and (reward <= -env_cfg.diverge_penalty).all()
    assert np.asarray(diverging.state.k).tolist() == [0] * N and not np.asarray(diverging.state.loop.diverged).any()
    assert ag.stored_transitions(obs, terminated, truncated, infos)[1].tolist() == [1.0] * N


def test_common_clock_truncates_every_environment_at_the_boundary():
    # catches common_clock ignored (an environment reset mid-episode would run to its own time limit), the
    # boundary off by one vector step, and every environment truncated at every step
    env_cfg = _tiny_env(horizon=0.3)  # 3 steps: the common boundary is after vector step 3
    dones = {}
    for clock in (False, True):
        venv = ag.AuvVectorEnv(N, config=env_cfg, common_clock=clock)
        venv.reset(seed=0)
        _, _, terminated, truncated, _ = venv.step(np.zeros((N, 3), np.float32))
        assert not (terminated | truncated).any()
        restart = np.array([True, False, False])  # environment 0 restarted, as after a divergence
        _, fresh = ag.vector_reset(env_cfg, jax.random.key(5), N)[1:]
        venv.state = jax.tree.map(lambda new, old: np.where(restart.reshape((N,) + (1,) * (new.ndim - 1)), new,
                                                            old), fresh, venv.state)
        assert np.asarray(venv.state.k).tolist() == [0, 1, 1]
        assert not venv.step(np.zeros((N, 3), np.float32))[3].any()
        _, _, terminated, truncated, _ = venv.step(np.zeros((N, 3), np.float32))
        dones[clock] = terminated | truncated
        assert not terminated.any()
    assert dones[False].tolist() == [False, True, True] and dones[True].tolist() == [True, True, True]


def test_vector_render_draws_one_frame_per_environment():
    # catches render drawing only the first environment, and a trace that is not restarted with a new episode
    venv = ag.AuvVectorEnv(2, config=_tiny_env(horizon=0.3), render_mode="rgb_array")
    assert ag.AuvVectorEnv(2, config=_tiny_env(horizon=0.3)).render() is None
    venv.reset(seed=0)
    for _ in range(3):  # the third step ends the episode: the traces start again at the fresh pose
        venv.step(np.zeros((2, 3), np.float32))
    frames = venv.render()
    assert len(frames) == 2 and all(f.ndim == 3 and f.dtype == np.uint8 for f in frames)
    assert [len(t) for t in venv._drawing.eta] == [1, 1]


def test_sanitize_keeps_non_finite_values_out_of_the_space():
    # catches a non-finite reward passed through, and the mask of changed transitions inverted
    obs = np.array([[np.nan, np.inf, 1.0], [1.0, 2.0, 3.0], [-np.inf, 0.0, 0.0]], np.float32)
    reward = np.array([np.nan, -1.0, -3.0], np.float32)
    out, r, bad = (np.asarray(x) for x in ag.sanitize(obs, reward, 100.0))
    assert np.isfinite(out).all() and out[0].tolist() == [0.0, ag.OBS_LIMIT, 1.0] and out[2, 0] == -ag.OBS_LIMIT
    assert r.tolist() == [-200.0, -1.0, -3.0] and bad.tolist() == [True, False, True]


def test_sb3_infos_mark_only_time_limits_as_truncations():
    # catches TimeLimit.truncated = truncated (a divergence at the time limit would then bootstrap) and
    # done = truncated or done = terminated alone
    terminated = np.array([True, False, True, False])
    truncated = np.array([False, True, True, False])
    final = np.array([np.arange(2.0) + i for i in range(4)] + [None], dtype=object)[:4]
    dones, infos = ag.sb3_infos(terminated, truncated, {"final_obs": final})
    assert dones.tolist() == [True, True, True, False]
    assert [i.get("TimeLimit.truncated") for i in infos] == [False, True, False, None]
    assert np.array_equal(infos[2]["terminal_observation"], final[2]) and infos[3] == {}


def test_ids_and_presets_reach_their_environments():
    # catches an id mapped to another preset, the preset keyword ignored, and a field keyword not applied
    assert all(i.startswith("auvjax/") for i in ag.IDS) and set(ag.IDS.values()) == {"paper", "realistic", "paths"}
    for env_id, preset in ag.IDS.items():
        assert gymnasium.spec(env_id).kwargs == {"preset": preset}
    for name in PRESETS:
        assert ag.env_config(name) == preset_config(name).env
    venv = gymnasium.make_vec("auvjax/Realistic-v0", num_envs=2, horizon=0.5)
    assert isinstance(venv, ag.AuvVectorEnv) and venv.num_envs == 2
    assert venv.env_cfg == preset_config("realistic").env.replace(sim=preset_config("realistic").env.sim.replace(
        horizon=0.5))
    assert venv.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.SAME_STEP


@pytest.mark.parametrize("make, says", [
    (lambda: ag.AuvVectorEnv(0), "num_envs must be an integer from 1"),
    (lambda: ag.AuvVectorEnv(2.5), "num_envs must be an integer"),
    (lambda: ag.AuvEnv(preset="nope"), "preset must be one of"),
    (lambda: ag.AuvEnv(render_mode="human"), "render_mode must be None or 'rgb_array'"),
    (lambda: ag.AuvEnv(horizon_s=3.0), "'horizon_s' is not an environment field"),
    (lambda: ag.AuvEnv(num_envs=3), "'num_envs' is not an environment field"),
    (lambda: ag.AuvEnv(horizon=-1.0), "argument --horizon: must be"),
    (lambda: ag.AuvEnv(disturbance="bogus"), "argument --disturbance"),
    (lambda: ag.AuvEnv(config=preset_config("tiny")), "config must be an auvjax.env.EnvConfig"),
    (lambda: ag.AuvEnv(config=_tiny_env()).reset(seed=-1), "seed must be an integer from 0"),
    (lambda: ag.AuvEnv(config=_tiny_env()).reset(seed=0, options={"x": 1}), "reset takes no options"),
    (lambda: ag.AuvVectorEnv(N, config=_tiny_env()).step(np.zeros((N, 3))), "call reset() before step()"),
])
def test_bad_arguments_are_one_clear_error(make, says):
    # catches a bad argument reaching JAX (a traceback from inside a trace, or a silent wrong environment)
    with pytest.raises((ValueError, RuntimeError)) as err:
        make()
    assert says in str(err.value) and "\n" not in str(err.value) and str(err.value).startswith("auvjax.gym: ")


def test_bad_actions_are_one_clear_error():
    # catches actions of the wrong shape broadcast into the program (one action for every environment)
    venv = ag.AuvVectorEnv(N, config=_tiny_env(horizon=0.3))
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"^auvjax.gym: actions must have shape \(3, 3\), got \(3,\)$"):
        venv.step(np.zeros(3))


def test_sb3_vec_env_wraps_the_vector_env():
    # catches an adapter SB3 cannot use (wrong spaces, a step not through step_async/step_wait) and SB3's seed not
    # reaching the first reset (TD3(seed=s) would not draw from the seed's train stream)
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import VecEnv

    env_cfg = _tiny_env(horizon=0.3)
    venv = ag.sb3_vec_env(num_envs=N, config=env_cfg)
    assert isinstance(venv, VecEnv) and venv.num_envs == N
    assert venv.observation_space.shape == (envlib.obs_dim(env_cfg),) and venv.action_space.shape == (3,)
    venv.seed(4)
    assert np.array_equal(venv.reset(), _raw(env_cfg, 4, [])[0][0]) and venv.get_attr("render_mode") == [None] * N
    for _ in range(3):
        obs, reward, dones, infos = venv.step(np.zeros((N, 3), np.float32))
    assert obs.shape == (N, envlib.obs_dim(env_cfg)) and reward.shape == (N,) and dones.all()
    assert all(i["TimeLimit.truncated"] for i in infos) and venv.env_is_wrapped(object) == [False] * N
    assert venv.counts == {"vector_steps": 3, "terminated": 0, "truncated": 3, "sanitized_transitions": 0}


@pytest.mark.slow
def test_gym_bench_writes_the_three_rates(tmp_path, capsys):
    # catches a way of stepping left out of the figures (or written under another name) and --json ignored
    import json

    from auvjax import gym_bench

    out = tmp_path / "bench.json"
    assert gym_bench.main(["--num-envs", "2", "--steps", "3", "--preset", "tiny", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert set(data["vector_steps_per_s"]) == {"scan", "jit", "gym"} and data["num_envs"] == 2
    assert all(rate > 0 for rate in data["vector_steps_per_s"].values())
    assert capsys.readouterr().out.count("vector steps/s") == 3
    from auvjax.bench.cli import COMMANDS

    assert COMMANDS["gym"].run is gym_bench.run_gym  # `python -m auvjax.bench gym` is the same measurement
