"""The relative observation: the same for any translation and rotation of the whole mission; environments of one
vmapped batch follow different path families and the trainer runs on them."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import closed_loop as cl
from auvjax import env as envlib
from auvjax.dynamics import rotate
from auvjax.programs import cached_jit
from auvjax.references import FAMILIES, ReferenceConfig
from auvjax.train import preset_config
from auvjax.trainer import make_trainer

THETA, SHIFT = 2.1, (137.0, -58.0)  # the rigid move of the whole mission: rotation [rad] and translation [m]


def _env(observation: str, estimate: bool = False) -> envlib.EnvConfig:
    ref = ReferenceConfig(reference="mix", families="+".join(FAMILIES), random_path=True)
    sim = cl.SimConfig(reference=ref, horizon=3.0, dtype="float64", estimate_disturbance=estimate)
    return envlib.EnvConfig(sim=sim, observation=observation)


def _moved(state: envlib.EnvState, sim: cl.SimConfig) -> envlib.EnvState:
    """The same mission rotated by THETA about the earth origin and translated by SHIFT: path, pose and the error
    integral move with it, the body-frame velocities stay."""
    c, s = jnp.cos(THETA), jnp.sin(THETA)
    shift = jnp.asarray([SHIFT[0], SHIFT[1], THETA])
    path = state.scen.path
    origin = rotate(c, s, jnp.append(path.origin, 0.0))[:2] + shift[:2]
    scen = state.scen.replace(path=path.replace(rotation=path.rotation + THETA, origin=origin))
    plant = state.loop.plant.replace(eta=rotate(c, s, state.loop.plant.eta) + shift)
    loop = state.loop.replace(plant=plant, z=rotate(c, s, state.loop.z))
    return state.replace(scen=scen, loop=loop, meas=cl.measure(sim, scen, loop, jnp.zeros(())))


def _observations(observation: str, key, estimate: bool = False):
    """Observations along 40 steps of one mission and of its moved copy, under the same random actions."""
    cfg = _env(observation, estimate)
    _, state = envlib.reset(key, cfg)
    moved = _moved(state, cfg.sim)
    step = jax.jit(lambda k, s, a: envlib.step(k, s, a, cfg))
    out = [[envlib.observe(cfg, state.meas)], [envlib.observe(cfg, moved.meas)]]
    for k in jax.random.split(jax.random.fold_in(key, 1), 40):
        action = jax.random.uniform(k, (3,), jnp.float64, -0.5, 0.5)
        for i, s in enumerate((state, moved)):
            obs, s, *_ = step(k, s, action)
            out[i].append(obs)
            state, moved = (s, moved) if i == 0 else (state, s)
    return np.asarray(out[0]), np.asarray(out[1])


@pytest.mark.slow
def test_relative_observation_is_invariant_to_moving_the_mission():
    """Fails if an absolute position, heading or the mission time sneaks into the relative observation (e.g. the
    error in the earth frame instead of the body frame, or eta[:2] / pos_scale appended); the extended observation,
    which does carry them, must change."""
    with jax.enable_x64(True):
        for seed in range(3):
            key = jax.random.key(seed)
            a, b = _observations("relative", key)
            assert a.shape == (41, envlib.obs_dim(_env("relative"))) and np.all(np.isfinite(a))
            np.testing.assert_allclose(a, b, atol=1e-6)
            assert np.abs(a[1:] - a[:1]).max() > 1e-2  # the mission moves: the check is not trivially passed
            e, f = _observations("extended", key)
            assert np.abs(e - f).max() > 0.1
        # the disturbance estimate is a body-frame force: with it the relative observation stays invariant
        a, b = _observations("relative", jax.random.key(0), estimate=True)
        assert a.shape == (41, envlib.obs_dim(_env("relative", True)))
        np.testing.assert_allclose(a, b, atol=1e-6)
        assert np.abs(a[1:, -3:]).max() > 1e-2


@pytest.mark.slow
def test_a_vmapped_batch_mixes_families_and_trains():
    """Fails if every environment of the batch follows one family (a path drawn once for the whole batch) or the
    trainer cannot step a batch of mixed paths with the relative observation."""
    cfg = preset_config("tiny")
    cfg = cfg.replace(env=cfg.env.replace(observation="relative", sim=cfg.env.sim.replace(
        reference=ReferenceConfig(reference="mix", random_path=True))), num_envs=16)
    _, states = jax.vmap(envlib.reset, in_axes=(0, None))(jax.random.split(jax.random.key(0), 16), cfg.env)
    assert len(set(np.asarray(states.scen.path.family).tolist())) >= 3
    trainer = make_trainer(cfg)
    ts, metrics = cached_jit(trainer.chunk)(cached_jit(trainer.init)(jax.random.key(1), cfg), cfg)
    assert np.isfinite(float(metrics["reward"])) and ts.obs.shape == (16, 24)


@pytest.mark.parametrize("prev_action_obs", [True, False])
@pytest.mark.parametrize("observation", envlib.OBSERVATIONS)
def test_obs_dim_matches_observe(observation, prev_action_obs):
    """Fails if obs_dim and observe disagree (the networks would be built for the wrong input width), with the
    previous action in the observation or dropped."""
    cfg = _env(observation).replace(sim=cl.SimConfig(reference=ReferenceConfig(reference="mix", random_path=True)),
                                    prev_action_obs=prev_action_obs)
    obs, _ = envlib.reset(jax.random.key(0), cfg)
    assert obs.shape == (envlib.obs_dim(cfg),)


@pytest.mark.parametrize("observation", ["extended", "relative"])
def test_dropping_the_previous_action_drops_exactly_it(observation):
    """With prev_action_obs off the observation is the same less its previous-action part: fails if another part
    is dropped, if the previous action stays, or if the option is ignored."""
    cfg = _env(observation)
    cfg = cfg.replace(sim=cfg.sim.replace(dtype="float32"))
    _, state = envlib.reset(jax.random.key(3), cfg)
    meas = state.meas.replace(tau_extra_prev=jnp.asarray([30.0, -80.0, 4.0]))  # 0.1 / -0.1 / 0.1 of the scale
    full = np.asarray(envlib.observe(cfg, meas))
    short = np.asarray(envlib.observe(cfg.replace(prev_action_obs=False), meas))
    np.testing.assert_array_equal(short, full[:-3])
    np.testing.assert_allclose(full[-3:], [0.1, -0.1, 0.1], rtol=1e-6)


def test_a_rate_penalty_without_the_previous_action_is_refused():
    """The action-rate penalty depends on the previous action: fails if training accepts it without that action in
    the observation (a reward the critic cannot see the cause of), or names another flag."""
    from auvjax.trainer import validate
    cfg = preset_config("tiny")
    validate(cfg.replace(env=cfg.env.replace(observation="extended", rate_weight=0.1)))
    with pytest.raises(ValueError, match="--rate-weight.*--prev-action-obs"):
        validate(cfg.replace(env=cfg.env.replace(observation="extended", rate_weight=0.1, prev_action_obs=False)))


def test_disturbance_estimate_rides_beside_the_law_and_tracks_the_disturbance():
    """Fails if estimate_disturbance also feeds d_hat into the nominal law (the loop would change), if the
    observation drops or rescales d_hat, or if the observer sees the nominal tau alone instead of the applied command
    (its estimate would carry the compensation: 90 N of error here, against the paper's d of 200 N)."""
    from auvjax import disturbances
    from auvjax.rollout import make_rollout

    sim = cl.SimConfig(horizon=10.0)
    sim = sim.replace(plant=sim.plant.replace(eps_mass=0.0, eps_damp=0.0),
                      controller=sim.controller.replace(dob_bandwidth=(10.0,) * 3))
    on = sim.replace(estimate_disturbance=True)
    key = jax.random.key(5)
    off_trace, on_trace = (make_rollout(s, 3, trajectory=True)(key)[2] for s in (sim, on))
    np.testing.assert_array_equal(np.asarray(off_trace.eta), np.asarray(on_trace.eta))
    cfg = envlib.EnvConfig(sim=on, observation="relative")
    assert envlib.obs_dim(cfg) == envlib.obs_dim(cfg.replace(sim=sim)) + 3
    _, state = envlib.reset(key, cfg)
    step = jax.jit(lambda k, s: envlib.step(k, s, jnp.asarray([0.3, -0.2, 0.1]), cfg))
    scale = np.asarray(cfg.action_scale)
    est, true = [], []
    for k in jax.random.split(key, 60):
        obs, state, *_ = step(k, state)
        est.append(np.asarray(obs[-3:]) * scale)
        mid = state.meas.t - 0.5 * on.dt  # the estimate is of the force over the sample just flown
        true.append(np.asarray(disturbances.force(mid, on.disturbance.components, state.scen.disturbance,
                                                  state.loop.dist)))
    np.testing.assert_allclose(est[-1], np.asarray(state.meas.d_hat), rtol=1e-5)
    # x and y, 2 s in (past the observer's 0.1 s settling): within a quarter of d's amplitude (the 1 rad/s d lags
    # by |j / (j + 10)| ~ 0.1); psi is left out: the one-sample inverse model misses the Munk moment's change
    # within a sample (the sway velocity swings by ~1 m/s), about 10 N m of the 14 N m d
    est, true = np.asarray(est)[20:, :2], np.asarray(true)[20:, :2]
    assert np.all(np.abs(est - true).max(axis=0) < 0.25 * np.abs(true).max(axis=0))
