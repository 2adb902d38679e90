"""A peer benchmark: auvjax's TD3 against sbx's TD3 (the JAX port of stable-baselines3) on the same problem.

    python experiments/bench_peers.py [--seeds 500,501,502] [--libraries auvjax,sbx] [--episodes N]
                                      [--eval-rollouts 64,256] [--out experiments/results/bench_peers]
                                      [--ttq-json experiments/results/time_to_quality.json | --no-ttq-json]
                                      [--sbx-no-grad-clip] [--sbx-common-clock] [--compile-cache DIR|off]
                                      [--auvjax-set NAME=VALUE ...]

sbx needs the optional extra `peers`, best in a venv of its own (the CPU torch wheel first, so pip does not pull
a CUDA build):

    python3 -m venv .venv-peers && .venv-peers/bin/python -m pip install torch==2.13.0 \
        && .venv-peers/bin/python -m pip install -e ".[peers]"
    .venv-peers/bin/python experiments/bench_peers.py

Both libraries train on the project's `paper` preset environment (`auvjax.env`, 64 environments), with the same
budget (the preset's episodes x episode steps, in vector steps of all 64 environments) and the hyperparameters read
from `preset_config("paper")` (`sbx_hyperparameters`), and are measured the way `python -m auvjax.bench ttq`
measures auvjax (`bench.time_to_quality`): the budget is split into 20 chunks (5% each); after every chunk L (the
nominal law) and LRL (L plus the library's actor as the compensator, `rollout.make_rollout`) run on the seed's
validation stream (`streams.stream_key(seed, "validation")`) with the clock paused; `reached_s` is the training
wall time (compile included, evaluation excluded) at the first chunk where `bench.beats_paper` holds there, and
the seed's test stream is evaluated once at that chunk (`test_reduction`; after the last chunk when never
reached, as bench ttq does). Unlike bench ttq, training goes on to the full budget and the final policy is then
evaluated on the test stream: the paired per-axis median MSE and the steady reductions, and the control effort a
thruster is asked for (control rate beside the oracle's on the same scenarios, saturation, peak |tau|; issue 12's
measures), so a lower MSE bought with chatter shows as such. The two final policies are also compared with each
other, paired on the same test scenarios: the per-rollout MSE ratio auvjax/sbx, median and quartiles per axis, a
scenario that diverged under either left out (and counted). The evaluation programs are compiled once, ahead of
time, and take the actor parameters as their argument.

A diagnostic: `--auvjax-set NAME=VALUE` (repeatable; the sweep's field names and value syntax, tuples as a/b/c)
trains a third entry, `auvjax-set`, beside the other two on every seed: auvjax with those fields changed, e.g.
every difference below that has a config field set to sbx's side. It is paired against sbx on the same test
scenarios as auvjax is, and listed with its own differences. Only the agent's and the loop's fields may change
(the environment, the budget and the evaluation are the benchmark's); such a run leaves the time-to-quality JSON
alone, since its `peers` are the preset's. A second diagnostic, `--sbx-common-clock`, puts sbx on auvjax's
episode clock: the adapter truncates every environment together at each multiple of the episode length in vector
steps, so a diverged environment, still reset at once, lives only to the common boundary, as auvjax's does with
`reset_diverged` (the JSON's sbx hyperparameters then hold `episode_clock: common`); it too leaves the
time-to-quality JSON alone.

The clock. Before every (library, seed) training JAX's in-memory caches are cleared (`jax.clear_caches`) and by
default the persistent compilation cache is off (`--compile-cache off`), so each seed compiles everything it runs,
as bench ttq's cold run does: auvjax's init and chunk programs (compiled ahead of time, timed, counted once per
seed), sbx's own jitted update and action selection and the adapter's jitted reset and step (compiled lazily
inside `learn`, where each is first called, and counted there). With `--compile-cache DIR` both libraries load
from that cache instead (a warm measurement).

The adapter (`VecCore`, pure JAX and NumPy, and `sb3_vec_env`, the stable-baselines3 `VecEnv` around it): the
project's jitted, vmapped `env.reset`/`env.step` of 64 environments, NumPy in and out; an environment that
finishes is reset at once (SB3's VecEnv contract) with its last observation in `infos[i]["terminal_observation"]`;
the time limit is a truncation (`infos[i]["TimeLimit.truncated"]`, which SB3's replay buffer bootstraps through, as
auvjax does) and a divergence a termination (no bootstrap, in both).

Differences between the two setups (also written into the JSON and the .md, `DIFFERENCES`):
- episode resets: auvjax resets all 64 environments together every episode and freezes a diverged one (its
  transitions are never stored) until then; the adapter resets an environment as soon as it diverges or reaches the
  time limit, so after a divergence it starts a fresh 200-step episode at once and the environments' episode
  clocks drift apart (not with `--sbx-common-clock`). The budget in vector steps is the same.
- non-finite transitions: auvjax's buffer never admits a transition with a non-finite observation, action or
  reward; SB3's buffer stores everything, so the adapter replaces non-finite entries of a terminal observation by 0
  (+-1e6 for infinities) and a non-finite reward by -2 x diverge_penalty (the largest cost a step can have); the
  count is reported (`sanitized_transitions`).
- warm-up: both run `warmup_steps` vector steps without updates; auvjax acts with clip(N(0, expl_noise^2)) (the
  nominal law plus exploration noise), SB3 with uniform random actions in [-1, 1]^3 (full-scale compensation).
- target networks: auvjax soft-updates the target actor and critics on the delayed actor steps only (every
  policy_delay critic updates, as in the TD3 paper); sbx after every critic update (the same tau, twice as often;
  auvjax's `target_update every-step` does the same).
- actor loss: auvjax -min(Q1, Q2)(s, pi(s)) with the preset's actor_q min (-Q1(s, pi(s)), the TD3 paper's, with
  actor_q q1); sbx -min(Q1, Q2)(s, pi(s)).
- critic loss: auvjax MSE(Q1, y) + MSE(Q2, y); sbx half of that (Adam is nearly invariant to the scale, but the
  gradient clip then acts on a gradient half as large; auvjax's `critic_loss half` does the same).
- gradient clip: sbx's TD3 has no max_grad_norm; the preset's global-norm clip is applied through sbx's own
  `optimizer_class` hook (optax.chain(clip_by_global_norm, adam), one per network, as auvjax clips each network
  apart); `--sbx-no-grad-clip` runs stock Adam.
- CAPS smoothness terms (caps_temporal, caps_spatial, caps_sigma): not in sbx; left out of its actor loss.
- non-finite updates: auvjax skips a TD3 step whose loss or gradient is not finite; sbx applies every step.
- actor output layer: auvjax initialises it near zero (an untrained compensator is a no-op); sbx uses flax's
  default initialisation.
- replay buffer: auvjax one device-resident ring of buffer_size transitions, two minibatches drawn per vector
  step; SB3 a host (NumPy) buffer of buffer_size // num_envs rows x num_envs columns, one draw of 2 x batch_size
  split in two, sampled with NumPy's global generator and moved to JAX every vector step.
- data path: auvjax runs a whole chunk (acting, stepping, storing, updating) as one jitted `lax.scan`; sbx
  crosses between Python, NumPy, torch (the buffer's samples) and JAX several times every vector step.
- randomness: both draw their environments from the seed's train stream, but consume it differently, so the
  training scenarios differ; sbx's network initialisation and noise come from its own seed (`TD3(seed=seed)`).
"""
from __future__ import annotations

import argparse
import importlib.metadata
import math
import shlex
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from common import pool  # noqa: E402

from auvjax import bench, cli, files  # noqa: E402
from auvjax import report as reports  # noqa: E402
from auvjax import env as envlib  # noqa: E402
from auvjax.config import config_to_dict, json_value  # noqa: E402
from auvjax.evaluation import comparison, compensator, eval_sim, oracle_sim  # noqa: E402
from auvjax.metrics import AXES  # noqa: E402
from auvjax.outcomes import OUTCOMES  # noqa: E402
from auvjax.rollout import make_rollout  # noqa: E402
from auvjax.stats import paired  # noqa: E402
from auvjax.streams import stream_key  # noqa: E402
from auvjax.sweep.spec import Fields, format_value, parse_grid  # noqa: E402
from auvjax.train import percent, preset_config  # noqa: E402
from auvjax.trainer import ACT_DIM, TrainConfig, compile_trainer, make_trainer  # noqa: E402

PROG = "python experiments/bench_peers.py"
LIBRARIES = ("auvjax", "sbx")
VARIANT = "auvjax-set"  # auvjax with --auvjax-set's fields changed, trained beside the others when asked for
FIXED_BY_BENCH = ("num_envs", "episodes", "num_chunks", "eval_rollouts", "eval_horizon")  # besides every env field
PEERS = ("sbx",)  # the libraries that go into the time-to-quality JSON's `peers` object
DEFAULT_SEEDS = (500, 501, 502)  # fresh seeds, never used while developing
NUM_CHECKPOINTS = 20  # evaluation checkpoints: the budget in 5% chunks, as bench ttq's paper preset
PRESET = "paper"
DEFAULT_OUT = "experiments/results/bench_peers"
DEFAULT_TTQ_JSON = "experiments/results/time_to_quality.json"
OBS_LIMIT = 1e6  # what an infinite entry of a terminal observation becomes (NaN becomes 0)
PEER_PACKAGES = ("sbx-rl", "stable-baselines3", "gymnasium", "torch", "jax", "jaxlib", "flax", "optax", "numpy")

DIFFERENCES = (
    ("episode resets", "all environments reset together every episode; a diverged one is frozen (its transitions "
     "never stored) until then", "an environment is reset as soon as it diverges or reaches the time limit (SB3 "
     "VecEnv auto-reset), so episode clocks drift apart; same budget in vector steps"),
    ("non-finite transitions", "never stored", "stored with non-finite terminal-observation entries replaced by 0 "
     "(+-1e6 for infinities) and a non-finite reward by -2 x diverge_penalty; counted (sanitized_transitions)"),
    ("warm-up", "warmup_steps vector steps with clip(N(0, expl_noise^2)) actions (nominal law plus noise)",
     "learning_starts = warmup_steps x num_envs transitions with uniform random actions in [-1, 1]^3"),
    ("target networks", "soft-updated on the delayed actor steps (every policy_delay critic updates)",
     "soft-updated after every critic update (same tau)"),
    ("actor loss", "-Q1(s, pi(s))", "-min(Q1, Q2)(s, pi(s))"),
    ("critic loss", "MSE(Q1, y) + MSE(Q2, y)", "0.5 x (MSE(Q1, y) + MSE(Q2, y))"),
    ("gradient clip", "global norm max_grad_norm per network", "no TD3 option; applied through the policy's "
     "optimizer_class (optax.chain(clip_by_global_norm, adam)) unless --sbx-no-grad-clip"),
    ("CAPS smoothness terms", "caps_temporal, caps_spatial, caps_sigma in the actor loss", "not available: left out"),
    ("non-finite updates", "skipped (parameters keep their last finite values)", "applied"),
    ("actor output layer", "initialised near zero (an untrained compensator is a no-op)", "flax default init"),
    ("replay buffer", "one device-resident ring of buffer_size transitions; two minibatches per vector step",
     "host NumPy buffer of buffer_size // num_envs rows x num_envs columns; one draw of 2 x batch_size split in two"),
    ("data path", "a whole chunk is one jitted lax.scan", "Python, NumPy, torch and JAX every vector step"),
    ("randomness", "environments from the seed's train stream", "environments from the seed's train stream, "
     "consumed differently (other training scenarios); networks and noise from TD3(seed=seed)"),
)
NOT_IN_SBX = ("caps_temporal", "caps_spatial", "caps_sigma")  # TD3Config fields sbx has no counterpart for
COMMON_CLOCK = ("an environment is reset as soon as it diverges, and all are truncated together at the common "
                "episode boundary (--sbx-common-clock: auvjax's clock with reset_diverged)")


def differences(cfg: TrainConfig, common_clock: bool = False) -> list[tuple[str, str, str]]:
    """DIFFERENCES with auvjax's side read from `cfg` where the config can change it (the critic the actor ascends,
    the target schedule, the critic loss's scale, the clip and CAPS weights, the warm-up's actions, the actor's
    output init and the resets; options absent from the config read as their defaults), and sbx's resets on the
    common clock when `common_clock`."""
    td3 = cfg.td3
    target_update = getattr(td3, "target_update", "delayed")
    caps = (td3.caps_temporal, td3.caps_spatial)
    own = {"actor loss": "-min(Q1, Q2)(s, pi(s)) (actor_q min)" if getattr(td3, "actor_q", "q1") == "min" else None,
           "warm-up": "warmup_steps vector steps with uniform actions in [-1, 1]^3 (warmup_action uniform)"
                      if getattr(cfg, "warmup_action", "noise") == "uniform" else None,
           "actor output layer": "flax default init (actor_init default)"
                                 if getattr(td3, "actor_init", "near-zero") == "default" else None,
           "episode resets": "all environments reset together every episode; a diverged one is reset at once with a "
                             "fresh scenario (reset_diverged)" if getattr(cfg, "reset_diverged", False) else None,
           "target networks": {"critic-every-step": "target critic after every critic update, target actor on the "
                                                     "delayed actor steps (target_update critic-every-step)",
                               "every-step": "both soft-updated after every critic update, before the delayed actor "
                                             "step (target_update every-step)"}.get(target_update),
           "critic loss": "0.5 x (MSE(Q1, y) + MSE(Q2, y)) (critic_loss half)"
                          if getattr(td3, "critic_loss", "sum") == "half" else None,
           "gradient clip": "none (max_grad_norm 0)" if td3.max_grad_norm <= 0 else None,
           "CAPS smoothness terms": "off (caps_temporal and caps_spatial 0)" if not any(caps) else None}
    theirs = {"episode resets": COMMON_CLOCK if common_clock else None}
    return [(topic, own.get(topic) or left, theirs.get(topic) or right) for topic, left, right in DIFFERENCES]


def difference_rows(cfg: TrainConfig, common_clock: bool = False) -> list[dict]:
    """`differences(cfg, common_clock)` as the report's rows (topic, auvjax's side, sbx's side)."""
    return [{"topic": topic, "auvjax": left, "sbx": right} for topic, left, right in differences(cfg, common_clock)]


# --- configuration and the hyperparameter mapping -----------------------------------------------------------------

def bench_config(episodes: int | None = None) -> TrainConfig:
    """The `paper` preset with `episodes` (default the preset's) and NUM_CHECKPOINTS chunks."""
    cfg = preset_config(PRESET)
    return cfg.replace(episodes=cfg.episodes if episodes is None else episodes, num_chunks=NUM_CHECKPOINTS)


def auvjax_overrides(items, cfg: TrainConfig) -> dict:
    """`--auvjax-set NAME=VALUE` items as {field: value}, each a field of the agent or the loop that the benchmark
    does not fix; cli.UsageError naming the flag otherwise."""
    fields, out = Fields(cfg), {}
    for text in items:
        name, values = parse_grid(text, fields, "--auvjax-set")
        if len(values) != 1:
            raise cli.UsageError(f"argument --auvjax-set: {name}: expected one value, got {len(values)}")
        if fields.paths[name][0] == "env" or name in FIXED_BY_BENCH:
            raise cli.UsageError(f"argument --auvjax-set: {name} is fixed by the benchmark (every library trains "
                                 f"on the same environment and budget and is evaluated alike)")
        if name in out:
            raise cli.UsageError(f"argument --auvjax-set: {name} given twice")
        out[name] = values[0]
    return out


def library_configs(cfg: TrainConfig, overrides: dict) -> dict[str, TrainConfig]:
    """Each library's config: `cfg` for auvjax and sbx, and with `overrides` set for the VARIANT when any."""
    cfgs = {lib: cfg for lib in LIBRARIES}
    if overrides:
        cfgs[VARIANT] = Fields(cfg).apply(cfg, overrides)
    return cfgs


def is_auvjax(lib: str) -> bool:
    """Whether `lib` is trained by auvjax's own trainer (the preset's or the VARIANT)."""
    return lib in ("auvjax", VARIANT)


def sbx_hyperparameters(cfg: TrainConfig, grad_clip: bool = True, common_clock: bool = False) -> dict:
    """sbx TD3's arguments for `cfg` (plain data: no sbx import), plus the budget and what sbx cannot take;
    `episode_clock` "common" only with `common_clock` (absent: SB3's own clock per environment, as in the reports
    made before the option)."""
    td3, n = cfg.td3, cfg.num_envs
    clock = {"episode_clock": "common"} if common_clock else {}
    return {
        "td3_kwargs": {"learning_rate": td3.actor_lr, "qf_learning_rate": td3.critic_lr,
                       "buffer_size": cfg.buffer_size, "learning_starts": cfg.warmup_steps * n,
                       "batch_size": td3.batch_size, "tau": td3.xi, "gamma": td3.gamma, "train_freq": [1, "step"],
                       "gradient_steps": cfg.updates_per_step, "policy_delay": td3.policy_delay,
                       "target_policy_noise": td3.policy_noise, "target_noise_clip": td3.noise_clip},
        "policy_kwargs": {"net_arch": {"pi": list(td3.actor_hidden), "qf": list(td3.critic_hidden)},
                          "n_critics": 2, "layer_norm": bool(getattr(td3, "critic_layer_norm", False))},
        "action_noise": {"kind": "NormalActionNoise", "mean": [0.0] * ACT_DIM, "sigma": [td3.expl_noise] * ACT_DIM},
        "grad_clip_global_norm": td3.max_grad_norm if grad_clip and td3.max_grad_norm > 0 else None,
        "num_envs": n,
        "total_vector_steps": cfg.total_steps,
        "total_timesteps": cfg.total_steps * n,
        "chunk_timesteps": cfg.chunk_steps * n,
        "not_in_sbx": {name: getattr(td3, name) for name in NOT_IN_SBX},
        **clock,
    }


def auvjax_hyperparameters(cfg: TrainConfig) -> dict:
    """auvjax's TD3 config and loop sizes, as plain data."""
    return {"td3": config_to_dict(cfg.td3), "num_envs": cfg.num_envs, "episodes": cfg.episodes,
            "episode_steps": cfg.env.episode_steps, "warmup_steps": cfg.warmup_steps,
            "updates_per_step": cfg.updates_per_step, "buffer_size": cfg.buffer_size,
            "total_vector_steps": cfg.total_steps, "chunk_vector_steps": cfg.chunk_steps}


def clipped_adam(max_norm: float):
    """An sbx `optimizer_class`: optax Adam after a global-norm gradient clip at `max_norm`."""
    import optax

    def make(learning_rate, **kwargs):
        """The optimizer sbx's policy asks for (`optimizer_class(learning_rate=..., **optimizer_kwargs)`)."""
        return optax.chain(optax.clip_by_global_norm(max_norm), optax.adam(learning_rate, **kwargs))

    return make


# --- the adapter --------------------------------------------------------------------------------------------------

def sanitize(obs, reward, penalty: float):
    """(obs with NaN -> 0 and +-inf -> +-OBS_LIMIT, reward with non-finite -> -2 penalty, mask of changed rows)."""
    bad = ~(jnp.all(jnp.isfinite(obs), axis=-1) & jnp.isfinite(reward))
    obs = jnp.nan_to_num(obs, nan=0.0, posinf=OBS_LIMIT, neginf=-OBS_LIMIT)
    return obs, jnp.where(jnp.isfinite(reward), reward, -2.0 * penalty).astype(reward.dtype), bad


_v_reset = jax.vmap(envlib.reset, in_axes=(0, None))
_v_step = jax.vmap(envlib.step, in_axes=(0, 0, 0, None))


@jax.jit
def vec_fresh(env_cfg: envlib.EnvConfig, key, state, obs, done):
    """(key, obs, state) with the environments where `done` reset (a fresh draw each) and the others kept."""
    key, k = jax.random.split(key)
    new_obs, new_state = _v_reset(jax.random.split(k, done.shape[0]), env_cfg)
    pick = lambda new, old: jnp.where(done.reshape(done.shape + (1,) * (new.ndim - 1)), new, old)
    return key, pick(new_obs, obs), jax.tree.map(pick, new_state, state)


@jax.jit
def vec_step(env_cfg: envlib.EnvConfig, key, state, action):
    """(key, obs, state, reward, terminated, truncated, sanitized) of one step of every environment (no reset);
    the config is an argument, so configs that differ only in traced fields share the compiled program."""
    key, k = jax.random.split(key)
    obs, state, reward, terminated, truncated, _ = _v_step(jax.random.split(k, action.shape[0]), state, action,
                                                           env_cfg)
    obs, reward, bad = sanitize(obs, reward, env_cfg.diverge_penalty)
    return key, obs, state, reward, terminated, truncated, bad


def step_infos(terminated, truncated, terminal_obs) -> tuple[np.ndarray, list[dict]]:
    """SB3's (dones, infos) of one vector step: done = terminated or truncated; a done environment's info holds its
    last observation and `TimeLimit.truncated` (the time limit without a divergence: bootstrap through it)."""
    terminated, truncated = np.asarray(terminated, bool), np.asarray(truncated, bool)
    dones = terminated | truncated
    infos: list[dict] = [{} for _ in range(dones.shape[0])]
    for i in np.flatnonzero(dones):
        infos[i] = {"terminal_observation": terminal_obs[i],
                    "TimeLimit.truncated": bool(truncated[i] and not terminated[i])}
    return dones, infos


class VecCore:
    """`num_envs` environments of `env_cfg` behind NumPy `reset()`/`step(actions)` with SB3's VecEnv semantics
    (immediate reset, `terminal_observation`, `TimeLimit.truncated`); needs neither gymnasium nor SB3. With
    `common_clock` every environment is also truncated at each multiple of the episode length in vector steps, as
    auvjax's trainer resets them all together (a diverged one, reset at once, never reaches its own time limit
    before that boundary)."""

    def __init__(self, env_cfg: envlib.EnvConfig, num_envs: int, key, common_clock: bool = False):
        self.env_cfg, self.num_envs, self.common_clock = env_cfg, num_envs, common_clock
        self.obs_dim, self.act_dim = envlib.obs_dim(env_cfg), ACT_DIM
        self._key, self.state = key, None
        self.counts = {"vector_steps": 0, "terminated": 0, "truncated": 0, "sanitized_transitions": 0}

    def reset(self) -> np.ndarray:
        """Reset every environment; returns the observations (num_envs, obs_dim)."""
        obs, state = jax.eval_shape(_v_reset, jax.random.split(self._key, self.num_envs), self.env_cfg)
        zeros = lambda tree: jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), tree)
        self._key, obs, self.state = vec_fresh(self.env_cfg, self._key, zeros(state), zeros(obs),
                                               jnp.ones(self.num_envs, bool))
        return np.array(obs)

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        """Step every environment with `actions` (num_envs, 3) in [-1, 1]: (obs, rewards, dones, infos); an
        environment that finished is reset at once, its last observation in its info."""
        action = jnp.asarray(np.asarray(actions, np.float32).reshape(self.num_envs, self.act_dim))
        self._key, obs_j, self.state, reward, terminated, truncated, bad = vec_step(self.env_cfg, self._key,
                                                                                    self.state, action)
        term_obs, reward, terminated, truncated, bad = (np.array(x) for x in jax.device_get(
            (obs_j, reward, terminated, truncated, bad)))
        if self.common_clock and (self.counts["vector_steps"] + 1) % self.env_cfg.episode_steps == 0:
            truncated = np.ones_like(truncated)
        dones, infos = step_infos(terminated, truncated, term_obs)
        obs = term_obs
        if dones.any():
            self._key, obs_j, self.state = vec_fresh(self.env_cfg, self._key, self.state, obs_j, jnp.asarray(dones))
            obs = np.array(obs_j)
        self.counts["vector_steps"] += 1
        self.counts["terminated"] += int(terminated.sum())
        self.counts["truncated"] += int((truncated & ~terminated).sum())
        self.counts["sanitized_transitions"] += int(bad.sum())
        return obs, reward, dones, infos


def sb3_vec_env(core: VecCore):
    """The stable-baselines3 `VecEnv` around `core` (imports gymnasium and SB3)."""
    from gymnasium import spaces
    from stable_baselines3.common.vec_env import VecEnv

    class AuvVecEnv(VecEnv):
        """auvjax's environments as an SB3 VecEnv (a thin shell over `VecCore`)."""

        def __init__(self, core: VecCore):
            self.core, self._actions = core, None
            obs_space = spaces.Box(-np.inf, np.inf, (core.obs_dim,), np.float32)
            super().__init__(core.num_envs, obs_space, spaces.Box(-1.0, 1.0, (core.act_dim,), np.float32))

        def reset(self):
            """Reset every environment (the scenario draws come from the core's key, not from SB3's seeds)."""
            self._reset_seeds()
            self._reset_options()
            return self.core.reset()

        def step_async(self, actions):
            """Remember the actions for `step_wait`."""
            self._actions = actions

        def step_wait(self):
            """Step the core with the remembered actions."""
            return self.core.step(self._actions)

        def close(self):
            """Nothing to release."""

        def get_attr(self, attr_name, indices=None):
            """`render_mode` is None; anything else is read off the core."""
            n = len(list(self._get_indices(indices)))
            return [None if attr_name == "render_mode" else getattr(self.core, attr_name)] * n

        def set_attr(self, attr_name, value, indices=None):
            """Set an attribute of the core (shared by all environments)."""
            setattr(self.core, attr_name, value)

        def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
            """Call a method of the core once per index."""
            return [getattr(self.core, method_name)(*method_args, **method_kwargs)
                    for _ in self._get_indices(indices)]

        def env_is_wrapped(self, wrapper_class, indices=None):
            """No gymnasium wrappers here."""
            return [False] * len(list(self._get_indices(indices)))

    return AuvVecEnv(core)


# --- the two libraries, chunk by chunk -----------------------------------------------------------------------------

def sbx_actor(cfg: TrainConfig):
    """sbx's TD3 actor module for `cfg`'s actor widths."""
    from sbx.td3.policies import Actor

    return Actor(net_arch=list(cfg.td3.actor_hidden), action_dim=ACT_DIM)


def sbx_policy(actor):
    """`(params, obs) -> action` of sbx's actor for one observation (the actor wants a batch axis)."""
    return lambda params, obs: actor.apply(params, obs[None])[0]


def example_params(lib: str, cfg: TrainConfig):
    """Actor parameters of the right structure for `lib` (to compile its evaluation before training)."""
    obs = jnp.zeros((1, envlib.obs_dim(cfg.env)))
    if is_auvjax(lib):
        from auvjax.td3 import td3_init

        return td3_init(jax.random.key(0), cfg.td3, obs.shape[1], ACT_DIM).actor_params
    return sbx_actor(cfg).init(jax.random.PRNGKey(0), obs)


class Evaluator:
    """The held-out programs, compiled once ahead of time: L, the oracle (the floor of the control rate, test
    only), and LRL of every library (its config in `cfgs`; one environment for all) with its actor parameters as
    the argument, on `n_validation` and `n_test` scenarios of a stream."""

    def __init__(self, cfgs: dict[str, TrainConfig], libraries, n_validation: int, n_test: int):
        cfg = cfgs["auvjax"]
        sim = eval_sim(cfg.env, cfg.eval_horizon)
        key = stream_key(0, "validation")
        self.counts = {"validation": n_validation, "test": n_test}
        self.programs = {("test", "oracle"): make_rollout(oracle_sim(sim), n_test).lower(key).compile()}
        for stream, n in self.counts.items():
            self.programs[stream, "L"] = make_rollout(sim, n).lower(key).compile()
            for lib in libraries:
                c = cfgs[lib]
                comp = compensator(c.env, c.td3, policy=None if is_auvjax(lib) else sbx_policy(sbx_actor(c)))
                run = make_rollout(sim, n, compensator=comp, action_scale=c.env.action_scale)
                self.programs[stream, lib] = run.lower(key, example_params(lib, c)).compile()

    def base(self, seed: int, stream: str, controller: str = "L") -> tuple:
        """(per_rollout, diverged) of L (or the oracle, on test) on the seed's stream, on the host."""
        return jax.device_get(self.programs[stream, controller](stream_key(seed, stream))[:2])

    def learned(self, lib: str, seed: int, stream: str, params) -> tuple:
        """(per_rollout, diverged) of LRL with `lib`'s actor `params` on the seed's stream, on the host."""
        return jax.device_get(self.programs[stream, lib](stream_key(seed, stream), params)[:2])


class AuvjaxRun:
    """auvjax's own trainer (`make_trainer`), one chunk at a time; init and chunk are compiled when it is built, as
    the train CLI compiles them (`compile_trainer`: side by side, and from the executable cache when it is on)."""

    def __init__(self, cfg: TrainConfig, seed: int, **_):
        self.cfg, self.key = cfg, stream_key(seed, "train")
        trainer = make_trainer(cfg)
        t = time.perf_counter()
        self._init, self._chunk, _ = compile_trainer(trainer, self.key, cfg)
        self.compile_s = time.perf_counter() - t
        self.state, self.sums = None, {"diverged": 0.0, "updates": 0.0, "skipped_updates": 0.0}

    def start(self) -> None:
        """Initialise agent, buffer and environments."""
        self.state = jax.block_until_ready(self._init(self.key, self.cfg))

    def chunk(self) -> None:
        """Train one chunk."""
        self.state, metrics = self._chunk(self.state, self.cfg)
        jax.block_until_ready(self.state)
        for name in self.sums:
            self.sums[name] += float(metrics[name])

    def actor_params(self):
        """The current actor parameters."""
        return self.state.agent.actor_params

    def vector_steps(self) -> int:
        """Vector steps trained so far."""
        return int(self.state.step)

    def training(self) -> dict:
        """Counts over the training so far (divergences, updates, skipped non-finite updates)."""
        return {"diverged_episodes": int(self.sums["diverged"]), "updates": int(self.sums["updates"]),
                "skipped_updates": int(self.sums["skipped_updates"])}


class SbxRun:
    """sbx's TD3 on the adapter, one chunk (`learn` of chunk_timesteps transitions) at a time."""

    def __init__(self, cfg: TrainConfig, seed: int, grad_clip: bool = True, common_clock: bool = False):
        from sbx import TD3
        from stable_baselines3.common.noise import NormalActionNoise

        self.hp = sbx_hyperparameters(cfg, grad_clip, common_clock)
        self.core = VecCore(cfg.env, cfg.num_envs, stream_key(seed, "train"), common_clock)
        policy_kwargs = dict(self.hp["policy_kwargs"])
        if self.hp["grad_clip_global_norm"] is not None:
            policy_kwargs["optimizer_class"] = clipped_adam(self.hp["grad_clip_global_norm"])
        noise = self.hp["action_noise"]
        kwargs = dict(self.hp["td3_kwargs"], train_freq=tuple(self.hp["td3_kwargs"]["train_freq"]))
        self.model = TD3("MlpPolicy", sb3_vec_env(self.core), policy_kwargs=policy_kwargs, seed=seed, verbose=0,
                         action_noise=NormalActionNoise(np.asarray(noise["mean"], np.float32),
                                                        np.asarray(noise["sigma"], np.float32)), **kwargs)
        self.compile_s, self._first = None, True

    def start(self) -> None:
        """Nothing beyond construction (the first `learn` resets the environments)."""

    def chunk(self) -> None:
        """Train one chunk: `learn` continues the run (no reset, same step counter)."""
        self.model.learn(total_timesteps=self.hp["chunk_timesteps"], reset_num_timesteps=self._first,
                         log_interval=None)
        self._first = False
        jax.block_until_ready(self.model.policy.actor_state.params)

    def actor_params(self):
        """The current actor parameters."""
        return self.model.policy.actor_state.params

    def vector_steps(self) -> int:
        """Vector steps trained so far."""
        return int(self.model.num_timesteps) // self.core.num_envs

    def training(self) -> dict:
        """Counts over the training so far (the adapter's terminations, truncations and sanitized transitions,
        sbx's gradient steps)."""
        c = self.core.counts
        return {"diverged_episodes": c["terminated"], "truncated_episodes": c["truncated"],
                "sanitized_transitions": c["sanitized_transitions"], "updates": int(self.model._n_updates)}


RUNS = {"auvjax": AuvjaxRun, "sbx": SbxRun, VARIANT: AuvjaxRun}


# --- one (library, seed): train, validate per chunk, test at the stop and at the end ------------------------------

def control_effort(summary: dict) -> dict:
    """A controller's control rate, saturation fraction and peak |tau| per axis, means over its non-diverged
    rollouts (`stats.summarize`)."""
    return {k: summary[k] for k in ("control_rate", "saturation_fraction", "peak_tau")}


def rate_over_oracle(control: dict) -> dict:
    """LRL's control rate over the oracle's per axis (None where the oracle's is 0), from a `_compact` result's
    `control`."""
    rate, floor = control["LRL"]["control_rate"], control["oracle"]["control_rate"]
    return {a: rate[a] / floor[a] if floor[a] else None for a in AXES}


def _compact(result: dict) -> dict:
    """The steady reductions, paired median MSE, outcomes and control effort of a `comparison` result."""
    pair = result["paired"]
    return {"control": {c: control_effort(result[c]) for c in ("L", "LRL", "oracle") if c in result},
            "reduction_of_means": pair["steady"]["reduction_of_means"],
            "reduction_median": pair["steady"]["reduction_median"],
            "whole_horizon": {"reduction_of_means": pair["reduction_of_means"],
                              "reduction_median": pair["reduction_median"]},
            "paired_median_mse": {c: {"mse": pair[c]["mse_median"], "mse_steady": pair[c]["mse_steady_median"]}
                                  for c in ("L", "LRL")},
            "paired": {"n": pair["n"], "excluded": pair["excluded"]},
            "outcomes": {c: result[c]["outcomes"] for c in ("L", "LRL")}}


def train_seed(lib: str, cfg: TrainConfig, seed: int, evaluator: Evaluator, base: dict, grad_clip: bool = True,
               log=print, common_clock: bool = False) -> tuple[dict, tuple]:
    """Train `lib` on `seed` to the full budget, validating after every chunk (sbx with `grad_clip` and
    `common_clock`); returns (its row, the final policy's test (per_rollout, diverged))."""
    jax.clear_caches()  # every (library, seed) compiles its own programs; the evaluator's are compiled already
    t = time.perf_counter()
    run = RUNS[lib](cfg, seed, grad_clip=grad_clip, common_clock=common_clock)
    run.start()
    train_s, eval_s = time.perf_counter() - t, 0.0
    history, reached = [], None
    for i in range(NUM_CHECKPOINTS):
        t = time.perf_counter()
        run.chunk()
        train_s += time.perf_counter() - t
        t = time.perf_counter()
        params = run.actor_params()
        val = comparison(base["validation"], evaluator.learned(lib, seed, "validation", params))
        passed = bench.beats_paper(val["paired"], val["L"], val["LRL"])
        steps = run.vector_steps()
        history.append({"chunk": i, "vector_steps": steps, "train_s": train_s,
                        "reduction_of_means": val["paired"]["steady"]["reduction_of_means"],
                        "outcomes": {c: val[c]["outcomes"] for c in ("L", "LRL")}, "passed": passed})
        if passed and reached is None:
            test = _compact(comparison(base["test"], evaluator.learned(lib, seed, "test", params)))
            reached = {"reached_s": train_s, "chunk": i, "vector_steps": steps, "test": test}
        eval_s += time.perf_counter() - t
        red = val["paired"]["steady"]["reduction_of_means"]
        log(f"  {lib} seed {seed} chunk {i + 1}/{NUM_CHECKPOINTS}: {steps} vector steps, train {train_s:.1f} s; "
            f"validation steady reduction of means " + "  ".join(f"{a} {percent(red[a])}" for a in AXES)
            + f"; passed {'yes' if passed else 'no'}"
            + (f" (first at chunk {reached['chunk'] + 1})" if reached else ""))
    t = time.perf_counter()
    final_run = evaluator.learned(lib, seed, "test", run.actor_params())
    final = _compact(comparison(base["test"], final_run, base["oracle"]))
    eval_s += time.perf_counter() - t
    at = reached["test"] if reached else final
    row = {"seed": seed, "reached_s": reached["reached_s"] if reached else None,
           "reached_chunk": reached["chunk"] if reached else None,
           "reached_vector_steps": reached["vector_steps"] if reached else None,
           "test_at": "reached" if reached else "final (never reached)",
           "test_reduction": at["reduction_of_means"], "test_reduction_median": at["reduction_median"],
           "test_outcomes": at["outcomes"], "train_s": train_s, "compile_s": run.compile_s, "eval_s": eval_s,
           "final": {"vector_steps": run.vector_steps(), **final}, "training": run.training(),
           "validation_history": history}
    return row, final_run


# --- auvjax against sbx, paired on the same test scenarios ---------------------------------------------------------

def pair_libraries(auvjax_run: tuple, sbx_run: tuple) -> dict:
    """Per-rollout MSE ratio auvjax/sbx of two final policies on the same scenarios (either diverged: left out)."""
    div_a, div_s = np.asarray(auvjax_run[1], bool), np.asarray(sbx_run[1], bool)
    block = paired({"sbx": sbx_run, "auvjax": auvjax_run}, base="sbx")
    vs = block["vs_base"]["auvjax"]
    return {"n": block["n"], "excluded": block["excluded"],
            "excluded_by": {"auvjax_only": int((div_a & ~div_s).sum()), "sbx_only": int((div_s & ~div_a).sum()),
                            "both": int((div_a & div_s).sum())},
            "ratio": vs["ratio"], "steady_ratio": vs["steady"]["ratio"],
            "reduction_median": vs["reduction_median"], "steady_reduction_median": vs["steady"]["reduction_median"],
            "median_mse": {lib: {"mse": block["summaries"][lib]["mse_median"],
                                 "mse_steady": block["summaries"][lib]["mse_steady_median"]}
                           for lib in ("auvjax", "sbx")}}


def pair_key(lib: str) -> str:
    """The report's key of `lib`'s (auvjax or the VARIANT) pairing against sbx."""
    return f"paired_{lib.replace('-', '_')}_vs_sbx"


# --- the time-to-quality JSON ------------------------------------------------------------------------------------

def peers_block(report: dict) -> dict:
    """The `peers` object for the time-to-quality JSON: per peer library its per-seed rows (and auvjax's, when it
    ran in the same run, for reference)."""
    libs = report["libraries"]
    keep = ("seed", "reached_s", "test_reduction", "test_reduction_median", "reached_chunk", "reached_vector_steps",
            "test_at", "test_outcomes", "train_s")
    rows = lambda lib: [{k: r[k] for k in keep} | {"final_test_reduction": r["final"]["reduction_of_means"]}
                        for r in libs[lib]["per_seed"]]
    out = {}
    for lib in PEERS:
        if lib in libs:
            out[lib] = {"per_seed": rows(lib), "summary": libs[lib]["summary"],
                        "versions": report["versions"], "hyperparameters": report["hyperparameters"][lib],
                        "eval_rollouts": report["eval_rollouts"], "budget": report["budget"],
                        "command": report["command"], "source": report["outputs"]["json"],
                        "auvjax_same_run": rows("auvjax") if "auvjax" in libs else None,
                        "note": "measured by experiments/bench_peers.py: the same stop rule, streams and clock as "
                                "bench ttq (reached_s: train wall seconds, compile included, evaluation "
                                "excluded), every seed compiling its own programs; see its differences list"}
    return out


def merge_peers(existing: dict, peers: dict) -> dict:
    """`existing` (a time-to-quality report) with its top-level `peers` replaced by `peers`; the rest kept."""
    return {**{k: v for k, v in existing.items() if k != "peers"}, "peers": peers}


def read_ttq_json(path: Path) -> dict | None:
    """The time-to-quality JSON at `path` (None when there is none); one line naming --ttq-json when unusable."""
    if not path.exists():
        return None
    try:
        data = files.read_json(path)
    except files.FileFormatError as err:
        cli.fail(PROG, f"argument --ttq-json: {err}")
    if not isinstance(data, dict):
        cli.fail(PROG, f"argument --ttq-json: {path} does not hold a JSON object")
    return data


# --- the report --------------------------------------------------------------------------------------------------

def versions() -> dict:
    """Installed versions of the packages the comparison depends on (None where absent)."""
    out = {}
    for name in PEER_PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def summary(rows: list[dict]) -> dict:
    """Median reached_s over seeds (a seed that never reached counts as infinitely late) and median reductions."""
    reached = [r["reached_s"] for r in rows if r["reached_s"] is not None]
    median = float(np.median(reached + [math.inf] * (len(rows) - len(reached))))
    med = lambda get: {a: float(np.nanmedian([math.nan if get(r)[a] is None else get(r)[a] for r in rows]))
                       for a in AXES}
    return {"median_reached_s": median if math.isfinite(median) else None, "seeds_reached": len(reached),
            "seeds": len(rows), "median_test_reduction": med(lambda r: r["test_reduction"]),
            "median_final_test_reduction": med(lambda r: r["final"]["reduction_of_means"]),
            "median_train_s": float(np.median([r["train_s"] for r in rows]))}


def _axes(block, fmt=percent) -> str:
    return " / ".join("n/a" if block is None or block[a] is None else fmt(block[a]) for a in AXES)


def _num(value) -> str:
    return f"{value:.3g}"


def _sci(value) -> str:
    return f"{value:.2e}"


def _lost(outcomes: dict) -> str:
    return "/".join(str(outcomes[o]) for o in OUTCOMES)


def _quart(ratio: dict, a: str) -> str:
    m = ratio["median"][a]
    return "n/a" if m is None else f"{m:.3g} [{ratio['q25'][a]:.2g}, {ratio['q75'][a]:.2g}]"


def markdown(report: dict) -> str:
    """The .md report: per library and seed, the paired auvjax-vs-sbx table, hyperparameters and differences."""
    b, ev = report["budget"], report["eval_rollouts"]
    lines = ["# Peer benchmark: auvjax TD3 against sbx TD3", "",
             f"`{report['command']}` on {report['environment']['cpu_model']} ({report['environment']['cpu_count']} "
             f"CPUs, {report['environment']['backend']}), versions: "
             + ", ".join(f"{k} {v}" for k, v in report["versions"].items() if v) + ".", "",
             f"Preset `{report['preset']}`: {b['num_envs']} environments, {b['total_vector_steps']} vector steps "
             f"({b['episodes']} episodes x {b['episode_steps']} steps), {b['checkpoints']} checkpoints of "
             f"{b['chunk_vector_steps']} vector steps; validation {ev['validation']} and test {ev['test']} "
             f"rollouts of {report['eval_horizon_s']:g} s per seed (steady window from {report['steady_t0_s']:g} s).",
             "", f"Stop rule: {report['criterion']}.", "", f"Clock: {report['clock']}", "",
             "## Per library and seed", "",
             "| library | seed | reached_s | vector steps to reach | test reduction at reach x / y / psi | "
             "train_s (full budget) | final steady reduction of means x / y / psi | final steady median reduction "
             "x / y / psi | final paired median steady MSE x / y / psi, LRL (L) | final outcomes L; LRL "
             "(tracked/heading_lost/diverged) | training divergences |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for lib, block in report["libraries"].items():
        for r in block["per_seed"]:
            f = r["final"]
            reached = "not reached" if r["reached_s"] is None else f"{r['reached_s']:.1f}"
            steps = "-" if r["reached_vector_steps"] is None else str(r["reached_vector_steps"])
            at = _axes(r["test_reduction"]) if r["reached_s"] is not None else "-"
            lines.append(f"| {lib} | {r['seed']} | {reached} | {steps} | {at} | {r['train_s']:.1f} | "
                         f"{_axes(f['reduction_of_means'])} | {_axes(f['reduction_median'])} | "
                         f"{_axes(f['paired_median_mse']['LRL']['mse_steady'], _sci)} "
                         f"({_axes(f['paired_median_mse']['L']['mse_steady'], _sci)}) | "
                         f"{_lost(f['outcomes']['L'])}; {_lost(f['outcomes']['LRL'])} | "
                         f"{r['training']['diverged_episodes']} |")
    lines += ["", "| library | median reached_s | seeds reached | median test reduction x / y / psi | "
              "median final test reduction x / y / psi | median train_s |", "|---|---|---|---|---|---|"]
    for lib, block in report["libraries"].items():
        s = block["summary"]
        med = "not reached" if s["median_reached_s"] is None else f"{s['median_reached_s']:.1f}"
        lines.append(f"| {lib} | {med} | {s['seeds_reached']} of {s['seeds']} | {_axes(s['median_test_reduction'])} | "
                     f"{_axes(s['median_final_test_reduction'])} | {s['median_train_s']:.1f} |")
    lines += ["", "## Control effort of the final policies (test)", "",
              "What a thruster is asked for (issue 12's measures): the LRL control rate mean |tau_k - tau_k-1| / T "
              "and its ratio to the oracle's on the same scenarios (the oracle: the true model with the disturbance "
              "fed forward, exactly the work the task needs; issue 12 asks for at most 2x), the compensator's "
              "saturation fraction (|a| > 0.99; at most 0.05) and peak |tau|; means over each controller's "
              "non-diverged rollouts, per axis x / y / psi.", "",
              "| library | seed | LRL control rate [N/s, N/s, N m/s] | rate / oracle | saturation | peak abs(tau) "
              "[N, N, N m] | L's rate | oracle's rate |", "|---|---|---|---|---|---|---|---|"]
    for lib, block in report["libraries"].items():
        for r in block["per_seed"]:
            c = r["final"]["control"]
            lines.append(f"| {lib} | {r['seed']} | {_axes(c['LRL']['control_rate'], _num)} | "
                         f"{_axes(rate_over_oracle(c), _num)} | {_axes(c['LRL']['saturation_fraction'], _num)} | "
                         f"{_axes(c['LRL']['peak_tau'], _num)} | {_axes(c['L']['control_rate'], _num)} | "
                         f"{_axes(c['oracle']['control_rate'], _num)} |")
    for lib in ("auvjax", VARIANT):
        pair = report.get(pair_key(lib))
        if not pair:
            continue
        lines += ["", f"## {lib} against sbx, paired on the same test scenarios", "",
                  f"Final policies; per-rollout MSE ratio {lib} / sbx (below 1: {lib} tracks better), median "
                  "[q25, q75]; a scenario that diverged under either is left out.", "",
                  f"| seed | kept | left out ({lib} only / sbx only / both) | ratio x | y | psi | steady ratio x | y | "
                  "psi |", "|---|---|---|---|---|---|---|---|---|"]
        for label, p in [(str(r["seed"]), r) for r in pair["per_seed"]] + [("pooled", pair["pooled"])]:
            e = p["excluded_by"]
            lines.append(f"| {label} | {p['n']} | {p['excluded']} ({e['auvjax_only']} / {e['sbx_only']} / "
                         f"{e['both']}) | " + " | ".join(_quart(p["ratio"], a) for a in AXES) + " | "
                         + " | ".join(_quart(p["steady_ratio"], a) for a in AXES) + " |")
    lines += ["", "## Hyperparameters", "", "| setting | auvjax | sbx |", "|---|---|---|"]
    hp = report["hyperparameters"]
    if "sbx" in hp and "auvjax" in hp:
        a, s = hp["auvjax"]["td3"], hp["sbx"]
        k = s["td3_kwargs"]
        for name, left, right in (
                ("actor / critic widths", f"{a['actor_hidden']} / {a['critic_hidden']}",
                 f"{s['policy_kwargs']['net_arch']['pi']} / {s['policy_kwargs']['net_arch']['qf']}"),
                ("batch size", a["batch_size"], k["batch_size"]), ("gamma", a["gamma"], k["gamma"]),
                ("tau (xi)", a["xi"], k["tau"]), ("policy delay", a["policy_delay"], k["policy_delay"]),
                ("target noise / clip", f"{a['policy_noise']} / {a['noise_clip']}",
                 f"{k['target_policy_noise']} / {k['target_noise_clip']}"),
                ("exploration noise sigma", a["expl_noise"], s["action_noise"]["sigma"][0]),
                ("actor / critic learning rate", f"{a['actor_lr']} / {a['critic_lr']}",
                 f"{k['learning_rate']} / {k['qf_learning_rate']}"),
                ("buffer size", hp["auvjax"]["buffer_size"], k["buffer_size"]),
                ("warm-up", f"{hp['auvjax']['warmup_steps']} vector steps",
                 f"learning_starts {k['learning_starts']} transitions"),
                ("updates per vector step", hp["auvjax"]["updates_per_step"],
                 f"gradient_steps {k['gradient_steps']}, train_freq {k['train_freq']}"),
                ("gradient clip (global norm)", a["max_grad_norm"], s["grad_clip_global_norm"]),
                ("CAPS temporal / spatial / sigma", f"{a['caps_temporal']} / {a['caps_spatial']} / {a['caps_sigma']}",
                 "not available")):
            lines.append(f"| {name} | {left} | {right} |")
    tables = [("Differences between the two setups", "auvjax", report["differences"])]
    variant = report.get("auvjax_set")
    if variant:
        tables.append((f"{VARIANT}: auvjax with " + ", ".join(f"{k} = {format_value(x)}"
                                                             for k, x in variant["fields"].items()),
                       VARIANT, variant["differences"]))
    for heading, column, rows in tables:
        lines += ["", f"## {heading}", "", f"| topic | {column} | sbx |", "|---|---|---|"]
        lines += [f"| {d['topic']} | {d['auvjax']} | {d['sbx']} |" for d in rows]
    return "\n".join(lines) + "\n"


# --- command line ------------------------------------------------------------------------------------------------

def _seeds(text: str) -> list[int]:
    seeds = [cli.bounded(int, 0, 2**31 - 1)(p.strip()) for p in text.split(",") if p.strip()]
    if not seeds or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"expected distinct comma-separated seeds 0 to 2147483647, got {text!r}")
    return seeds


def _libraries(text: str) -> list[str]:
    libs = [p.strip() for p in text.split(",") if p.strip()]
    if not libs or len(set(libs)) != len(libs) or any(lib not in LIBRARIES for lib in libs):
        raise argparse.ArgumentTypeError(f"expected distinct comma-separated names from {','.join(LIBRARIES)}, "
                                         f"got {text!r}")
    return libs


def _rollouts(text: str) -> tuple[int, int]:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected VALIDATION,TEST (two integers 1 to 1048576), got {text!r}")
    return tuple(cli.bounded(int, 1, 1 << 20)(p) for p in parts)


def parse(argv) -> argparse.Namespace:
    """Command-line options (bad input: one line naming the flag, exit 2)."""
    cfg = preset_config(PRESET)
    n_val, n_test = bench.ttq_rollouts(argparse.Namespace(validation_rollouts=None, test_rollouts=None, quick=False))
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=_seeds, default=list(DEFAULT_SEEDS), metavar="S,S,...",
                   help=f"seeds, each with its own train, validation and test streams "
                        f"[default: {','.join(map(str, DEFAULT_SEEDS))}]")
    p.add_argument("--libraries", type=_libraries, default=list(LIBRARIES), metavar="NAME,...",
                   help=f"which libraries to train, from {','.join(LIBRARIES)} [default: {','.join(LIBRARIES)}]")
    p.add_argument("--episodes", type=cli.bounded(int, 1, 10**7), default=None,
                   help=f"training episodes of {cfg.env.episode_steps} vector steps (a smaller value for a smoke "
                        f"run) [default: the preset's, {cfg.episodes}]")
    p.add_argument("--eval-rollouts", type=_rollouts, default=(n_val, n_test), metavar="VALIDATION,TEST",
                   help=f"validation and test scenarios per seed [default: {n_val},{n_test}, as bench ttq]")
    p.add_argument("--out", default=DEFAULT_OUT,
                   help=f"output path without suffix: writes OUT.json and OUT.md [default: {DEFAULT_OUT}]")
    p.add_argument("--ttq-json", default=DEFAULT_TTQ_JSON, metavar="PATH",
                   help=f"if this time-to-quality JSON exists, add or replace its top-level `peers` object "
                        f"[default: {DEFAULT_TTQ_JSON}]")
    p.add_argument("--no-ttq-json", action="store_true", help="leave the time-to-quality JSON alone")
    p.add_argument("--sbx-no-grad-clip", action="store_true",
                   help="stock Adam for sbx (no global-norm gradient clip through its optimizer_class)")
    p.add_argument("--sbx-common-clock", action="store_true",
                   help="a diagnostic: sbx's environments all truncated together at every episode boundary, as "
                        "auvjax's with reset_diverged (a diverged one still reset at once); leaves the "
                        "time-to-quality JSON alone")
    p.add_argument("--compile-cache", default="off", metavar="DIR|off",
                   help="persistent XLA compilation cache for both libraries; 'off' makes every seed compile "
                        "everything it runs, as bench ttq's cold run [default: off]")
    p.add_argument("--auvjax-set", action="append", default=[], metavar="NAME=VALUE",
                   help=f"(repeatable) also train `{VARIANT}`: auvjax with this agent or loop field changed (the "
                        f"sweep's names; tuples as a/b/c), paired against sbx as auvjax is; leaves the "
                        f"time-to-quality JSON alone")
    args = p.parse_args(argv)
    args.cfg = bench_config(args.episodes)
    if args.cfg.total_steps % NUM_CHECKPOINTS:
        p.error(f"argument --episodes: {args.cfg.total_steps} vector steps do not split into {NUM_CHECKPOINTS} "
                f"equal chunks")
    try:
        args.overrides = auvjax_overrides(args.auvjax_set, args.cfg)
        args.cfgs = library_configs(args.cfg, args.overrides)
    except ValueError as err:  # cli.UsageError among them, and a config that does not validate
        p.error(str(err))
    return args


def output_paths(out: str, prog: str = PROG) -> tuple[Path, Path]:
    """OUT.json and OUT.md for `--out` (a trailing .json or .md is dropped), checked writable before any work; errors
    name `prog`."""
    text = str(out)
    stem = Path(text[:-len(Path(text).suffix)]) if Path(text).suffix in (".json", ".md") else Path(text)
    if not text.strip() or not stem.name:
        cli.fail(prog, f"argument --out: expected a path, got {text!r}")
    return (cli.output_file(prog, "--out", stem.parent / f"{stem.name}.json"),
            cli.output_file(prog, "--out", stem.parent / f"{stem.name}.md"))


def check_sbx(libraries) -> None:
    """One line naming --libraries when sbx is asked for but the `peers` extra is not installed."""
    if "sbx" not in libraries:
        return
    try:
        import gymnasium  # noqa: F401
        import sbx  # noqa: F401
        import stable_baselines3  # noqa: F401
    except ImportError as err:
        cli.fail(PROG, f"argument --libraries: sbx needs the optional extra `peers` (pip install -e \".[peers]\", "
                       f"see this script's docstring): {err}")


def main(argv=None) -> int:
    """Check the outputs, train every library on every seed, evaluate, and write the JSON, the .md and `peers`."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse(argv)
    json_path, md_path = output_paths(args.out)
    ttq_path, ttq = None, None
    if not args.no_ttq_json and not args.overrides and not args.sbx_common_clock:
        ttq_path = Path(args.ttq_json) if str(args.ttq_json).strip() else None
        if ttq_path is None:
            cli.fail(PROG, "argument --ttq-json: expected a path, got ''")
        ttq = read_ttq_json(ttq_path)
        if ttq is not None:
            cli.output_file(PROG, "--ttq-json", ttq_path)
    check_sbx(args.libraries)
    cache = cli.use_compile_cache(args.compile_cache, PROG)
    cfg, cfgs, seeds = args.cfg, args.cfgs, args.seeds
    libs = list(args.libraries)
    if args.overrides:  # trained right after auvjax (or first), so each seed's auvjax runs sit side by side
        libs.insert(libs.index("auvjax") + 1 if "auvjax" in libs else 0, VARIANT)
    n_val, n_test = args.eval_rollouts
    command = shlex.join(["python", "experiments/bench_peers.py", *argv])
    load_at_start = bench.load_average()
    t_all = time.perf_counter()
    print(f"peer benchmark: {', '.join(libs)} on preset {PRESET}, seeds {seeds}; {cfg.num_envs} envs x "
          f"{cfg.total_steps} vector steps in {NUM_CHECKPOINTS} chunks; {n_val} validation / {n_test} test rollouts; "
          f"compilation cache {cache or 'off'}; {jax.default_backend()}, load average {load_at_start}", flush=True)
    t = time.perf_counter()
    evaluator = Evaluator(cfgs, libs, n_val, n_test)
    print(f"compiled the evaluation programs in {time.perf_counter() - t:.1f} s", flush=True)

    rows: dict[str, list] = {lib: [] for lib in libs}
    finals: dict[str, list] = {lib: [] for lib in libs}
    for seed in seeds:
        base = {stream: evaluator.base(seed, stream) for stream in ("validation", "test")}
        base["oracle"] = evaluator.base(seed, "test", "oracle")
        for lib in libs:
            row, final_run = train_seed(lib, cfgs[lib], seed, evaluator, base, grad_clip=not args.sbx_no_grad_clip,
                                        common_clock=args.sbx_common_clock)
            rows[lib].append(row)
            finals[lib].append(final_run)
            when = "not reached" if row["reached_s"] is None else \
                f"reached in {row['reached_s']:.1f} s at {row['reached_vector_steps']} vector steps"
            print(f"{lib} seed {seed}: {when}; test reduction ({row['test_at']}) {_axes(row['test_reduction'])}; "
                  f"full budget {row['train_s']:.1f} s, final test steady reduction of means "
                  f"{_axes(row['final']['reduction_of_means'])}, median {_axes(row['final']['reduction_median'])}; "
                  f"outcomes L {_lost(row['final']['outcomes']['L'])}, LRL {_lost(row['final']['outcomes']['LRL'])}",
                  flush=True)

    grad_clip = not args.sbx_no_grad_clip
    report = {
        "benchmark": "bench_peers", "command": command, "environment": bench.environment(load_at_start),
        "versions": versions(), "preset": PRESET, "seeds": seeds, "libraries_run": libs,
        "budget": {"num_envs": cfg.num_envs, "episodes": cfg.episodes, "episode_steps": cfg.env.episode_steps,
                   "total_vector_steps": cfg.total_steps, "transitions": cfg.total_steps * cfg.num_envs,
                   "checkpoints": NUM_CHECKPOINTS, "chunk_vector_steps": cfg.chunk_steps},
        "eval_rollouts": {"validation": n_val, "test": n_test}, "eval_horizon_s": cfg.eval_horizon,
        "steady_t0_s": cfg.env.sim.steady_t0, "criterion": bench.CRITERION, "paper_reduction": bench.PAPER_REDUCTION,
        "clock": "train_s / reached_s: wall seconds of building the run (auvjax: compiling init and chunk; sbx: the "
                 "model, whose programs compile inside its first learn call) and of the chunks, evaluation "
                 "excluded (eval_s); JAX's caches cleared before every library and seed; compilation cache "
                 f"{cache or 'off'}",
        "compile_cache": None if cache is None else str(cache),
        "hyperparameters": {"auvjax": auvjax_hyperparameters(cfg),
                            "sbx": sbx_hyperparameters(cfg, grad_clip, args.sbx_common_clock)},
        "config": config_to_dict(cfg),
        "differences": difference_rows(cfg, args.sbx_common_clock),
        "libraries": {lib: {"per_seed": rows[lib], "summary": summary(rows[lib])} for lib in libs},
        "outputs": {"json": str(json_path), "md": str(md_path)},
    }
    if args.overrides:
        v = cfgs[VARIANT]
        report["hyperparameters"][VARIANT] = auvjax_hyperparameters(v)
        report["auvjax_set"] = {"fields": {k: json_value(x) for k, x in args.overrides.items()},
                                "config": config_to_dict(v),
                                "differences": difference_rows(v, args.sbx_common_clock)}
    for lib in ("auvjax", VARIANT):
        if lib in libs and "sbx" in libs:
            per_seed = [{"seed": s, **pair_libraries(a, b)} for s, a, b in zip(seeds, finals[lib], finals["sbx"])]
            report[pair_key(lib)] = {
                "per_seed": per_seed, "pooled": pair_libraries(pool(finals[lib]), pool(finals["sbx"])),
                "note": f"final policies on each seed's test stream; ratio = {lib} / sbx per rollout (MSE whole "
                        "horizon, steady_ratio the steady window); scenarios diverged under either left out"}
    report["wall_s"] = time.perf_counter() - t_all
    report = files.finite_json(report)
    with cli.writing(PROG, "--out", json_path):
        report = reports.write(json_path, report, markdown)
    print(f"wrote {json_path} and {md_path}")
    for lib in ("auvjax", VARIANT):
        if pair_key(lib) in report:
            p = report[pair_key(lib)]["pooled"]
            print(f"{lib} / sbx per-rollout MSE ratio, pooled over seeds ({p['n']} scenarios kept, {p['excluded']} "
                  f"left out): " + "  ".join(f"{a} {_quart(p['ratio'], a)}" for a in AXES))
    for topic, left, right in differences(cfg, args.sbx_common_clock):
        print(f"difference, {topic}: auvjax {left}; sbx {right}")
    peers = peers_block(report)
    if (args.overrides or args.sbx_common_clock) and not args.no_ttq_json:
        print(f"--auvjax-set or --sbx-common-clock given: {args.ttq_json} left alone (its peers are the preset's)")
    if ttq_path is not None and not peers:
        print(f"no peer library ran: {ttq_path} left alone")
    if ttq_path is not None and peers:
        ttq = read_ttq_json(ttq_path)  # again: keep whatever else changed in it during the run
        if ttq is None:
            print(f"{ttq_path} does not exist: no `peers` written")
        else:
            with cli.writing(PROG, "--ttq-json", ttq_path):
                reports.write(ttq_path, merge_peers(ttq, peers))
            print(f"replaced `peers` ({', '.join(peers)}) in {ttq_path}")
    print(f"done in {report['wall_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
