"""The observation history (`obs_history` k): the window the environment keeps, the same window in evaluation, and
k = 1 unchanged."""
import jax
import jax.numpy as jnp
import numpy as np

from auvjax import closed_loop as cl
from auvjax import env as envlib
from auvjax.evaluation import compensator
from auvjax.rollout import make_rollout
from auvjax.td3 import TD3Config

K = 3
SIM = cl.SimConfig(start="on-reference", horizon=0.5)  # five samples of 0.1 s


def cfg_of(k: int, observation: str = "extended") -> envlib.EnvConfig:
    """A tiny environment (0.5 s episodes) with a history of k samples."""
    return envlib.EnvConfig(sim=SIM, observation=observation, obs_history=k)


def actions(n: int) -> jax.Array:
    """n distinct actions, so consecutive observations differ (their previous-action part at least)."""
    return 0.5 * jnp.sin(jnp.arange(3 * n, dtype=jnp.float32).reshape(n, 3))


def test_the_window_holds_the_last_k_observations_newest_first():
    """After reset the window is the first observation k times; after n steps it is the last k one-sample
    observations, newest first, each equal to `observe` of its own measurement; after a done (a fresh reset) it is
    the new first observation k times again. Catches a shift that keeps the newest at the end or drops the wrong
    sample (an off-by-one), a window started with zeros, and a reset that keeps the old episode's samples."""
    cfg = cfg_of(K)
    obs, state = envlib.reset(jax.random.key(0), cfg)
    one = np.asarray(envlib.observe(cfg, state.meas))
    assert obs.shape == (envlib.obs_dim(cfg),) == (K * one.size,)
    np.testing.assert_array_equal(np.asarray(obs), np.tile(one, K))
    raw = [one]
    for i, a in enumerate(actions(5)):
        obs, state, *_ = envlib.step(jax.random.key(10 + i), state, a, cfg)
        raw.append(np.asarray(envlib.observe(cfg, state.meas)))
    assert not np.array_equal(raw[-1], raw[-2])
    np.testing.assert_array_equal(np.asarray(obs), np.concatenate(raw[::-1][:K]))
    fresh_obs, fresh = envlib.reset(jax.random.key(1), cfg)
    np.testing.assert_array_equal(np.asarray(fresh_obs), np.tile(np.asarray(envlib.observe(cfg, fresh.meas)), K))


def test_evaluation_feeds_the_actor_the_training_window():
    """A policy that reads its whole observation, flown by `make_rollout` through `evaluation.compensator`, gives
    at every sample the correction the same policy gives on the environment's observation when the environment is
    driven by the same corrections: the two windows agree sample by sample. Catches a window carried in training
    but not in evaluation (or pushed twice, or started otherwise than `env.reset` starts it)."""
    cfg = cfg_of(K)
    weights = jax.random.normal(jax.random.key(3), (3, envlib.obs_dim(cfg))) / 10
    policy = lambda params, obs: jnp.tanh(params @ obs)
    sim = SIM.replace(start="on-reference")
    comp = compensator(cfg, TD3Config(), weights, policy=policy)
    _, _, trace = make_rollout(sim, 1, trajectory=True, compensator=comp)(jax.random.key(5))
    extra = np.asarray(trace.tau_extra)[:, :, 0]
    # the environment with the same scenario: the rollout draws it as env.reset does without phase and offset
    env_cfg = cfg.replace(random_phase=False, offset_std=(0.0, 0.0, 0.0))
    scen, dstate = cl.draw_scenario(jax.random.split(jax.random.key(5), (1, 2))[0, 0], sim, 0.0)
    loop = cl.initial_state(sim, scen, dstate)
    meas = cl.measure(sim, scen, loop, jnp.zeros(()))
    one = envlib.observe(env_cfg, meas)
    state = envlib.EnvState(scen, loop, meas, jnp.zeros((), jnp.int32), envlib.window_start(env_cfg, one))
    obs = envlib.stacked(one, state.window)
    scale = np.asarray(cfg.action_scale)
    for i in range(len(extra)):  # five samples: the window fills and shifts
        a = policy(weights, obs)
        np.testing.assert_allclose(scale * np.asarray(a), extra[i], rtol=1e-5, atol=1e-4)
        obs, state, *_ = envlib.step(jax.random.key(0), state, a, env_cfg)


def test_history_one_is_the_observation_alone():
    """With k = 1 the state keeps no window (no new leaf: checkpoints and state hashes as before) and the
    observation is `observe`'s. Catches a window of one sample stored anyway."""
    cfg = cfg_of(1)
    obs, state = envlib.reset(jax.random.key(0), cfg)
    assert state.window is None
    np.testing.assert_array_equal(np.asarray(obs), np.asarray(envlib.observe(cfg, state.meas)))
    assert envlib.obs_dim(cfg) == envlib.sample_dim(cfg) == 23


def test_the_gym_environment_carries_the_window():
    """The gymnasium environment's observation space is k samples long and a step shifts the window by one sample
    (the environment state carries it). Catches a space sized for one sample."""
    gym = __import__("pytest").importorskip("auvjax.gym")
    env = gym.AuvEnv(config=cfg_of(K))
    obs, _ = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape == (envlib.obs_dim(cfg_of(K)),)
    after, *_ = env.step(np.zeros(3, np.float32))
    n = envlib.sample_dim(cfg_of(K))
    np.testing.assert_array_equal(after[n:], obs[:-n])
