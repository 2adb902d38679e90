"""auvjax's environment for Gymnasium (the optional extra `gym`): `AuvVectorEnv`, a `gymnasium.vector.VectorEnv` over
the jitted, batched `auvjax.env.reset`/`step` (one device call per vector step); `AuvEnv`, a single
`gymnasium.Env`; the ids `auvjax/Paper-v0`, `auvjax/Realistic-v0` and `auvjax/Paths-v0` (registered on import);
and `sb3_vec_env`, the same environments as a stable-baselines3 `VecEnv`.

Conventions (docs/ecosystem.md): the action a in [-1, 1]^3 adds a * action_scale to the backstepping law's tau; the
reward is auvjax's (minus the tracking and action cost); a divergence `terminated`, the time limit `truncated`.
The vector env resets a finished environment in the same step (`AutoresetMode.SAME_STEP`): the observation it
returns is the new episode's first, and the finished episode's last is in `infos["final_obs"]` (masked by
`infos["_final_obs"]`); a replay buffer stores that as next_obs and bootstraps through a truncation, as auvjax's
trainer does (`stored_transitions`). Non-finite entries of an observation (a diverging rollout) become 0 or
+-OBS_LIMIT and a non-finite reward -2 x diverge_penalty (`infos["sanitized"]` marks them), so every observation
is in the space. `reset(seed=s)` draws from the seed's train stream (`auvjax.streams`).
"""
from __future__ import annotations

import functools
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from auvjax import env as envlib
from auvjax import programs
from auvjax.config import apply_updates, check_fields, field_paths
from auvjax.rollout import validate
from auvjax.streams import stream_key
from auvjax.train import PRESETS, preset_config

ACT_DIM = 3
OBS_LIMIT = 1e6  # what an infinite entry of an observation becomes (NaN becomes 0)
MAX_ENVS = 1 << 20
IDS = {"auvjax/Paper-v0": "paper", "auvjax/Realistic-v0": "realistic", "auvjax/Paths-v0": "paths"}
RENDER_MODES = ("rgb_array",)


def env_config(preset: str = "paper", config: envlib.EnvConfig | None = None, **fields) -> envlib.EnvConfig:
    """The environment of a training preset (`auvjax.train.preset_config(preset).env`), or `config`, with
    environment fields (by name, e.g. horizon=5.0) set; ValueError naming the argument for anything invalid."""
    if config is None:
        if preset not in PRESETS:
            raise ValueError(f"auvjax.gym: preset must be one of {', '.join(sorted(PRESETS))}, got {preset!r}")
        config = preset_config(preset).env
    elif not isinstance(config, envlib.EnvConfig):
        raise ValueError(f"auvjax.gym: config must be an auvjax.env.EnvConfig, got {type(config).__name__}")
    paths = field_paths(config)
    for name in fields:
        if name not in paths:
            raise ValueError(f"auvjax.gym: {name!r} is not an environment field (the environment flags of "
                             "python -m auvjax.train --help, with _ for -)")
    config = apply_updates(config, {paths[k]: v for k, v in fields.items()})
    try:
        check_fields(config, envlib.EnvConfig())
        validate(config.sim)
    except ValueError as err:  # check_fields and validate (a cli.UsageError): one line naming the flag
        raise ValueError(f"auvjax.gym: {err}") from None
    return config


def _count(value, name: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
        raise ValueError(f"auvjax.gym: {name} must be an integer from {low} to {high}, got {value!r}")
    return int(value)


def _render_mode(mode):
    if mode is not None and mode not in RENDER_MODES:
        raise ValueError(f"auvjax.gym: render_mode must be None or 'rgb_array', got {mode!r}")
    return mode


def _seed_key(seed) -> jax.Array:
    """The seed's train-stream key; ValueError unless `seed` is an integer from 0 to 2**31 - 1."""
    return stream_key(_count(seed, "seed", 0, 2**31 - 1), "train")


class _Seeded:
    """The reset's key for both environments (mixed in before the Gymnasium base class)."""

    _key = None

    def _reset_key(self, seed, options) -> jax.Array:
        """The key a reset draws from: the seed's train stream given `seed`, else the running key (a seed from
        Gymnasium's np_random on the first reset); seeds np_random too (the base class's reset)."""
        if options:
            raise ValueError(f"auvjax.gym: reset takes no options, got {options!r}")
        key = None if seed is None else _seed_key(seed)
        super().reset(seed=seed)
        if key is None:
            key = self._key if self._key is not None else _seed_key(int(self.np_random.integers(0, 2**31 - 1)))
        return key


def spaces_of(cfg: envlib.EnvConfig) -> tuple[spaces.Box, spaces.Box]:
    """(observation space, action space) of one environment: [-OBS_LIMIT, OBS_LIMIT]^obs_dim and [-1, 1]^3."""
    dtype = np.dtype(cfg.sim.dtype)
    return (spaces.Box(-OBS_LIMIT, OBS_LIMIT, (envlib.obs_dim(cfg),), dtype),
            spaces.Box(-1.0, 1.0, (ACT_DIM,), dtype))


def sanitize(obs, reward, penalty: float):
    """(obs with NaN -> 0 and +-inf -> +-OBS_LIMIT, reward with non-finite -> -2 penalty, mask of changed rows)."""
    bad = ~(jnp.all(jnp.isfinite(obs), axis=-1) & jnp.isfinite(reward))
    obs = jnp.nan_to_num(obs, nan=0.0, posinf=OBS_LIMIT, neginf=-OBS_LIMIT)
    return obs, jnp.where(jnp.isfinite(reward), reward, -2.0 * penalty).astype(reward.dtype), bad


_v_reset = jax.vmap(envlib.reset, in_axes=(0, None))
_v_step = jax.vmap(envlib.step, in_axes=(0, 0, 0, None))


@functools.partial(programs.cached_jit, static_argnums=(2,))
def vector_reset(env_cfg: envlib.EnvConfig, key, num_envs: int):
    """(key, obs, state) of `num_envs` fresh environments drawn from `key` (split once, then per environment)."""
    key, k = jax.random.split(key)
    obs, state = _v_reset(jax.random.split(k, num_envs), env_cfg)
    return key, obs, state


@programs.cached_jit
def vector_step(env_cfg: envlib.EnvConfig, key, state, action, clock_end):
    """One vector step with same-step autoreset, one program: (key, obs, state, final_obs, reward, terminated,
    truncated, sanitized, sq_err). `final_obs` is every environment's observation after the step; `obs` the same
    with the finished ones (terminated, truncated, or every one when `clock_end`) replaced by fresh draws."""
    n = action.shape[0]
    key, k = jax.random.split(key)
    final_obs, state, reward, terminated, truncated, info = _v_step(jax.random.split(k, n), state, action, env_cfg)
    final_obs, reward, bad = sanitize(final_obs, reward, env_cfg.diverge_penalty)
    truncated = truncated | clock_end
    done = terminated | truncated

    def fresh():
        new_key, k_new = jax.random.split(key)
        new_obs, new_state = _v_reset(jax.random.split(k_new, n), env_cfg)
        pick = lambda new, old: jnp.where(done.reshape(done.shape + (1,) * (new.ndim - 1)), new, old)
        return new_key, pick(new_obs, final_obs), jax.tree.map(pick, new_state, state)

    key, obs, state = jax.lax.cond(jnp.any(done), fresh, lambda: (key, final_obs, state))
    return key, obs, state, final_obs, reward, terminated, truncated, bad, info["sq_err"]


@programs.cached_jit
def _host_step(env_cfg: envlib.EnvConfig, key, state, action, clock_end):
    """`vector_step` with what goes to the host packed into one array (one transfer): (key, state, columns of obs,
    final_obs, reward, terminated, truncated, sanitized, sq_err)."""
    key, obs, state, final_obs, *rest, sq_err = vector_step(env_cfg, key, state, action, clock_end)
    flat = [x.astype(obs.dtype)[:, None] for x in rest]
    return key, state, jnp.concatenate([obs, final_obs, *flat, sq_err.astype(obs.dtype)], axis=1)


def stored_transitions(obs, terminated, truncated, infos) -> tuple[np.ndarray, np.ndarray]:
    """(next_obs, terminal) a replay buffer stores for one vector step of `AuvVectorEnv`, as auvjax's trainer does:
    next_obs the true last observation where an episode ended (`infos["final_obs"]`), else the returned one;
    terminal 1 on a divergence only, so a truncation bootstraps through its last observation."""
    next_obs = np.array(obs, copy=True)
    for i in np.flatnonzero(infos.get("_final_obs", np.zeros(len(obs), bool))):
        next_obs[i] = infos["final_obs"][i]
    return next_obs, np.asarray(terminated, next_obs.dtype)


class _Drawing:
    """The host-side trace of the environments a render draws (pose and reference per step)."""

    def __init__(self, num_envs: int):
        self.eta = [[] for _ in range(num_envs)]
        self.eta_d = [[] for _ in range(num_envs)]

    def record(self, state, restart) -> None:
        """Append every environment's pose and reference; a restarted environment's trace begins again."""
        eta, eta_d = (np.asarray(x).reshape(-1, 3) for x in jax.device_get((state.meas.eta, state.meas.eta_d)))
        for i in range(len(self.eta)):
            if restart[i]:
                self.eta[i], self.eta_d[i] = [], []
            self.eta[i].append(eta[i])
            self.eta_d[i].append(eta_d[i])


def draw_frame(eta_trace, eta_d_trace, tau_nominal, tau_extra, title: str = "") -> np.ndarray:
    """An RGB frame (H, W, 3 uint8): the reference's and the vehicle's paths so far, the vehicle as a hull at its
    pose, the reference point, and the nominal and compensating forces as arrows in the earth frame."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    eta, eta_d = np.asarray(eta_trace), np.asarray(eta_d_trace)
    fig = Figure(figsize=(4, 4), dpi=80)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.plot(eta_d[:, 1], eta_d[:, 0], "k--", lw=1, label="reference")
    ax.plot(eta[:, 1], eta[:, 0], "b-", lw=1, label="vehicle")
    x, y, psi = eta[-1]
    c, s = np.cos(psi), np.sin(psi)
    hull = np.array([[1.0, 0.0], [-0.6, 0.4], [-0.6, -0.4], [1.0, 0.0]])  # body (x forward, y starboard) [m]
    world = hull @ np.array([[c, s], [-s, c]]) + [x, y]
    ax.fill(world[:, 1], world[:, 0], color="tab:blue", alpha=0.6)
    ax.plot(eta_d[-1, 1], eta_d[-1, 0], "ko", ms=4)
    points = np.concatenate([eta[:, :2], eta_d[:, :2]])
    centre, span = (points.max(axis=0) + points.min(axis=0)) / 2, max(np.ptp(points, axis=0).max() + 4.0, 10.0)
    for tau, color, label in ((tau_nominal, "tab:green", "nominal tau"), (tau_extra, "tab:red", "compensation")):
        fx, fy = c * tau[0] - s * tau[1], s * tau[0] + c * tau[1]
        norm = max(np.hypot(tau_nominal[0], tau_nominal[1]), 1e-9)
        ax.arrow(y, x, 0.25 * span * fy / norm, 0.25 * span * fx / norm, color=color, width=0.01 * span,
                 label=label)
    ax.set_xlim(centre[1] - span / 2, centre[1] + span / 2)
    ax.set_ylim(centre[0] - span / 2, centre[0] + span / 2)
    ax.set_aspect("equal")
    ax.set_xlabel("y east [m]")
    ax.set_ylabel("x north [m]")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="lower left", fontsize=7, framealpha=0.6)
    fig.tight_layout()
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


class AuvVectorEnv(_Seeded, gymnasium.vector.VectorEnv):
    """`num_envs` auvjax environments (a preset's, or `config`, with `fields` set) stepped as one jitted program;
    same-step autoreset. `common_clock` also truncates every environment at each multiple of the episode length
    in vector steps (auvjax's trainer's clock: a diverged environment, reset at once, ends with the others)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": list(RENDER_MODES)}

    def __init__(self, num_envs: int = 64, preset: str = "paper", config: envlib.EnvConfig | None = None,
                 render_mode: str | None = None, common_clock: bool = False, **fields):
        self.num_envs = _count(num_envs, "num_envs", 1, MAX_ENVS)
        self.env_cfg = env_config(preset, config, **fields)
        self.render_mode = _render_mode(render_mode)
        self.common_clock = bool(common_clock)
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.env_cfg.sim.dt)}
        self.single_observation_space, self.single_action_space = spaces_of(self.env_cfg)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._dtype = np.dtype(self.env_cfg.sim.dtype)
        self.state, self.steps, self._drawing = None, 0, None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset every environment: from the seed's train stream given `seed`, else from the running key (a random
        seed on the first reset); returns (obs, {})."""
        self._key = self._reset_key(seed, options)
        self._key, obs, self.state = vector_reset(self.env_cfg, self._key, self.num_envs)
        self.steps = 0
        if self.render_mode is not None:
            self._drawing = _Drawing(self.num_envs)
            self._drawing.record(self.state, np.ones(self.num_envs, bool))
        return np.asarray(obs), {}

    def step(self, actions):
        """Step every environment with `actions` (num_envs, 3): (obs, rewards, terminated, truncated, infos); a
        finished environment is reset in the same step, its last observation in infos["final_obs"]."""
        if self.state is None:
            raise RuntimeError("auvjax.gym: call reset() before step()")
        action = np.asarray(actions, self._dtype)
        if action.shape != (self.num_envs, ACT_DIM):
            raise ValueError(f"auvjax.gym: actions must have shape ({self.num_envs}, {ACT_DIM}), got "
                             f"{np.shape(actions)}")
        clock_end = self.common_clock and (self.steps + 1) % self.env_cfg.episode_steps == 0
        self._key, self.state, host = _host_step(self.env_cfg, self._key, self.state, action, np.bool_(clock_end))
        d = self.single_observation_space.shape[0]
        columns = np.split(np.asarray(host), np.cumsum([d, d, 1, 1, 1, 1]), axis=1)
        obs, final_obs, reward, terminated, truncated, bad, sq_err = (np.ascontiguousarray(c) for c in columns)
        reward, terminated, truncated, bad = reward[:, 0], *(x[:, 0] > 0.5 for x in (terminated, truncated, bad))
        self.steps += 1
        done = terminated | truncated
        infos: dict[str, Any] = {"sq_err": sq_err, "_sq_err": np.ones(self.num_envs, bool),
                                 "sanitized": bad, "_sanitized": np.ones(self.num_envs, bool)}
        if done.any():
            final = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(done):
                final[i] = final_obs[i]
            infos.update(final_obs=final, _final_obs=done,
                         final_info={"sq_err": sq_err, "_sq_err": done}, _final_info=done)
        if self._drawing is not None:
            self._drawing.record(self.state, done)
        return obs, reward, terminated, truncated, infos

    def render(self):
        """One RGB frame per environment (`draw_frame`), or None without render_mode 'rgb_array'."""
        if self.render_mode is None or self._drawing is None:
            return None
        tau_n, tau_x = (np.asarray(x).reshape(-1, 3) for x in jax.device_get(
            (self.state.meas.tau_nominal, self.state.loop.tau_extra)))
        return tuple(draw_frame(self._drawing.eta[i], self._drawing.eta_d[i], tau_n[i], tau_x[i],
                                f"environment {i}, step {int(np.asarray(self.state.k)[i])}")
                     for i in range(self.num_envs))


_reset = programs.cached_jit(envlib.reset)  # executables kept between processes (`auvjax.programs`)
_step = programs.cached_jit(envlib.step)


class AuvEnv(_Seeded, gymnasium.Env):
    """One auvjax environment (a preset's, or `config`, with `fields` set) as a `gymnasium.Env`, jitted; after
    `terminated` or `truncated` call `reset`."""

    metadata = {"render_modes": list(RENDER_MODES)}

    def __init__(self, preset: str = "paper", config: envlib.EnvConfig | None = None,
                 render_mode: str | None = None, **fields):
        self.env_cfg = env_config(preset, config, **fields)
        self.render_mode = _render_mode(render_mode)
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.env_cfg.sim.dt)}
        self.observation_space, self.action_space = spaces_of(self.env_cfg)
        self._dtype = np.dtype(self.env_cfg.sim.dtype)
        self.state, self._drawing = None, None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Draw a scenario: from the seed's train stream given `seed`, else from the running key; (obs, {})."""
        self._key = self._reset_key(seed, options)
        self._key, k = jax.random.split(self._key)
        obs, self.state = _reset(k, self.env_cfg)
        if self.render_mode is not None:
            self._drawing = _Drawing(1)
            self._drawing.record(self.state, [True])
        return np.asarray(obs), {}

    def step(self, action):
        """Apply `action` (3,) in [-1, 1]: (obs, reward, terminated, truncated, {"sq_err", "sanitized"})."""
        if self.state is None:
            raise RuntimeError("auvjax.gym: call reset() before step()")
        a = np.asarray(action, self._dtype)
        if a.shape != (ACT_DIM,):
            raise ValueError(f"auvjax.gym: action must have shape ({ACT_DIM},), got {np.shape(action)}")
        self._key, k = jax.random.split(self._key)
        obs, self.state, reward, terminated, truncated, info = _step(k, self.state, jnp.asarray(a), self.env_cfg)
        obs, reward, bad = sanitize(obs, reward, self.env_cfg.diverge_penalty)
        obs, reward, terminated, truncated, bad, sq_err = jax.device_get(
            (obs, reward, terminated, truncated, bad, info["sq_err"]))
        if self._drawing is not None:
            self._drawing.record(self.state, [False])
        return (np.asarray(obs), float(reward), bool(terminated), bool(truncated),
                {"sq_err": np.asarray(sq_err), "sanitized": bool(bad)})

    def render(self):
        """The RGB frame of `draw_frame`, or None without render_mode 'rgb_array'."""
        if self.render_mode is None or self._drawing is None:
            return None
        tau_n, tau_x = jax.device_get((self.state.meas.tau_nominal, self.state.loop.tau_extra))
        return draw_frame(self._drawing.eta[0], self._drawing.eta_d[0], np.asarray(tau_n), np.asarray(tau_x),
                          f"step {int(self.state.k)}")


def sb3_infos(terminated, truncated, infos) -> tuple[np.ndarray, list[dict]]:
    """SB3's (dones, infos) of one `AuvVectorEnv` step: done = terminated or truncated; a done environment's info
    holds its last observation and `TimeLimit.truncated` (the time limit without a divergence: bootstrap)."""
    terminated, truncated = np.asarray(terminated, bool), np.asarray(truncated, bool)
    dones = terminated | truncated
    out: list[dict] = [{} for _ in range(dones.shape[0])]
    for i in np.flatnonzero(dones):
        out[i] = {"terminal_observation": infos["final_obs"][i],
                  "TimeLimit.truncated": bool(truncated[i] and not terminated[i])}
    return dones, out


def sb3_vec_env(env: AuvVectorEnv | None = None, **kwargs):
    """A stable-baselines3 `VecEnv` over `env` (or `AuvVectorEnv(**kwargs)`): SB3's immediate reset with
    infos[i]["terminal_observation"] and infos[i]["TimeLimit.truncated"] (a time limit without a divergence, which
    SB3's buffer bootstraps through); SB3's seed (`TD3(seed=s)`) is the first reset's. Imports SB3 here."""
    from stable_baselines3.common.vec_env import VecEnv

    class AuvSb3VecEnv(VecEnv):
        """`AuvVectorEnv` as an SB3 VecEnv; `counts` holds the vector steps, terminations, truncations and
        sanitized transitions so far."""

        def __init__(self, venv: AuvVectorEnv):
            self.venv, self._actions = venv, None
            self.counts = {"vector_steps": 0, "terminated": 0, "truncated": 0, "sanitized_transitions": 0}
            super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)

        def reset(self):
            """Reset every environment (from SB3's seed of the first environment when one was set)."""
            seed = self._seeds[0] if self._seeds else None
            self._reset_seeds()
            self._reset_options()
            return self.venv.reset(seed=seed)[0]

        def step_async(self, actions):
            """Remember the actions for `step_wait`."""
            self._actions = actions

        def step_wait(self):
            """Step the environments: (obs, rewards, dones, infos) in SB3's form."""
            obs, reward, terminated, truncated, infos = self.venv.step(self._actions)
            self.counts["vector_steps"] += 1
            self.counts["terminated"] += int(terminated.sum())
            self.counts["truncated"] += int((truncated & ~terminated).sum())
            self.counts["sanitized_transitions"] += int(infos["sanitized"].sum())
            return (obs, reward, *sb3_infos(terminated, truncated, infos))

        def close(self):
            """Close the Gymnasium environments."""
            self.venv.close()

        def get_attr(self, attr_name, indices=None):
            """An attribute of the Gymnasium vector env, once per index."""
            return [getattr(self.venv, attr_name)] * len(list(self._get_indices(indices)))

        def set_attr(self, attr_name, value, indices=None):
            """Set an attribute of the Gymnasium vector env (shared by all environments)."""
            setattr(self.venv, attr_name, value)

        def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
            """Call a method of the Gymnasium vector env once per index."""
            return [getattr(self.venv, method_name)(*method_args, **method_kwargs)
                    for _ in self._get_indices(indices)]

        def env_is_wrapped(self, wrapper_class, indices=None):
            """No gymnasium wrappers here."""
            return [False] * len(list(self._get_indices(indices)))

    return AuvSb3VecEnv(env if env is not None else AuvVectorEnv(**kwargs))


def register() -> None:
    """Register IDS with Gymnasium (`gymnasium.make(id, preset=..., **fields)`, `gymnasium.make_vec(id,
    num_envs=...)` for `AuvVectorEnv`); ids already registered are left alone."""
    for env_id, preset in IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, entry_point="auvjax.gym:AuvEnv", vector_entry_point="auvjax.gym:AuvVectorEnv",
                               kwargs={"preset": preset})


register()
