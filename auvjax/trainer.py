"""The scanned TD3 trainer: `make_trainer(cfg)` gives pure `init`, `chunk` and `train` functions;
`make_train(cfg)` the pure `train(key)` of one config.

All of training is `jax.lax.scan`: a chunk is one jitted scan over many vector steps (reset at episode
boundaries, act, step N vmapped environments, add to the replay buffer, `updates_per_step` TD3 updates);
`train(key, cfg)` scans over the chunks. The CLI instead drives the chunks from a short Python loop for
progress, logging and checkpoints; both give the same numbers. Every function takes the config as an
argument, so its traced fields may be vmapped (sweeps) while its static fields fix the program.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from auvjax import env as envlib
from auvjax import nstep, programs, threefry
from auvjax.buffer import ReplayBuffer, buffer_add, buffer_init, buffer_sample
from auvjax.config import field
from auvjax.td3 import TD3Config, TD3State, explore, td3_init, td3_update

ACT_DIM = 3


@struct.dataclass
class TrainConfig:
    """Environment, agent and loop sizes; loop lengths are static, learning values traced."""

    env: envlib.EnvConfig = envlib.EnvConfig()
    td3: TD3Config = TD3Config()
    num_envs: int = field(64, "environments stepped in parallel (vmapped)", static=True, low=1, high=1 << 20)
    episodes: int = field(20, "training episodes (all environments reset together)", static=True, low=1, high=10**7)
    warmup_steps: int = field(200, "vector steps with the nominal law plus warmup_action only, before updates",
                              static=True, low=0, high=10**8)
    warmup_action: str = field("noise", "the warm-up's compensation: noise (clip(N(0, expl_noise^2)) on top of the "
                               "nominal law) or uniform (U[-1, 1] per axis, as sbx and SB3 fill learning_starts)",
                               static=True, choices=("noise", "uniform"))
    updates_per_step: int = field(1, "TD3 updates per vector step", static=True, low=1, high=1000)
    n_step: int = field(1, "n-step returns: each stored transition sums n discounted rewards (fewer at an episode's "
                        "end) and bootstraps with gamma^n; 1 is TD3 as published", static=True, low=1, high=100)
    reset_diverged: bool = field(False, "reset a diverged environment at once with a fresh scenario (as SB3-style "
                                 "vector environments do) instead of freezing it until the common reset",
                                 static=True)
    threefry: str = field("unrolled", "the training stream's threefry hash: unrolled (auvjax/threefry.py: the same "
                          "random bits as rolled, fewer and faster kernels on the CPU) or rolled (JAX's own loop); "
                          "float results may move at rounding between the two (the paths and realistic presets "
                          "keep rolled for that)", static=True, choices=threefry.LOWERINGS)
    buffer_size: int = field(200_000, "replay buffer capacity (transitions)", static=True, low=1, high=10**9)
    num_chunks: int = field(10, "chunks (one jitted scan each) between progress reports and checkpoints; "
                            "must divide the total vector steps", static=True, low=1, high=10**6)
    eval_rollouts: int = field(256, "held-out randomised rollouts for the final evaluation", static=True,
                               low=1, high=1 << 22)
    eval_horizon: float = field(100.0, "length of each evaluation rollout [s]", static=True, low=1e-3, high=1e6)

    @property
    def total_steps(self) -> int:
        """Vector steps in the whole run."""
        return self.episodes * self.env.episode_steps

    @property
    def chunk_steps(self) -> int:
        """Vector steps per chunk."""
        return self.total_steps // self.num_chunks


@struct.dataclass
class Stats:
    """Per-chunk sums reduced inside the scan (turned into means by `chunk_metrics`)."""

    reward: jax.Array
    sq_err: jax.Array
    transitions: jax.Array
    diverged: jax.Array
    ep_return: jax.Array
    episodes: jax.Array
    critic_loss: jax.Array
    actor_loss: jax.Array
    q_mean: jax.Array
    updates: jax.Array
    actor_updates: jax.Array
    skipped: jax.Array


@struct.dataclass
class TrainState:
    """Everything that evolves: agent, buffer, environments, running returns, RNG key, vector-step count and, for
    n-step returns, the window of pending steps (else None)."""

    agent: TD3State
    buffer: ReplayBuffer
    env: envlib.EnvState
    obs: jax.Array
    ep_return: jax.Array
    key: jax.Array
    step: jax.Array
    window: nstep.Window | None = None


class Trainer(NamedTuple):
    """Pure functions of one static configuration."""

    init: callable
    chunk: callable
    train: callable


def _zero_stats() -> Stats:
    z = jnp.zeros((), jnp.float32)
    return Stats(z, jnp.zeros(3, jnp.float32), z, z, z, z, z, z, z, z, z, z)


def chunk_metrics(stats: Stats) -> dict:
    """Per-chunk means: reward per step, tracking MSE per axis, return, losses, Q; counts of diverged rollouts,
    updates and non-finite updates skipped."""
    n = jnp.maximum(stats.transitions, 1.0)
    nu = jnp.maximum(stats.updates, 1.0)
    return {"reward": stats.reward / n, "mse_x": stats.sq_err[0] / n, "mse_y": stats.sq_err[1] / n,
            "mse_psi": stats.sq_err[2] / n, "return": stats.ep_return / jnp.maximum(stats.episodes, 1.0),
            "critic_loss": stats.critic_loss / nu, "q_mean": stats.q_mean / nu,
            "actor_loss": stats.actor_loss / jnp.maximum(stats.actor_updates, 1.0), "diverged": stats.diverged,
            "updates": stats.updates, "skipped_updates": stats.skipped}


def validate(cfg: TrainConfig) -> None:
    """Raise ValueError naming the flag when loop sizes do not fit together."""
    if cfg.total_steps % cfg.num_chunks:
        raise ValueError(f"argument --num-chunks: must divide the {cfg.total_steps} vector steps "
                         f"(--episodes x episode steps)")
    if cfg.num_envs * cfg.n_step > cfg.buffer_size:
        raise ValueError("argument --buffer-size: must be at least --num-envs x --n-step")
    if cfg.eval_horizon < cfg.env.sim.dt:
        raise ValueError(f"argument --eval-horizon: must be at least one sample time --dt ({cfg.env.sim.dt:g} s), "
                         f"got {cfg.eval_horizon:g}")
    if cfg.env.sim.estimate_disturbance and cfg.env.observation == "paper":
        raise ValueError("argument --estimate-disturbance: needs --observation extended or relative (the paper's "
                         "state has no room for the estimate)")
    if cfg.env.sim.estimate_actuator and cfg.env.observation == "paper":
        raise ValueError("argument --estimate-actuator: needs --observation extended or relative (the paper's "
                         "state has no room for the estimate)")
    if (cfg.env.rate_weight > 0 or cfg.env.rate_from_base) and envlib.drops_previous_action(cfg.env):
        raise ValueError("argument --rate-weight / --rate-from-base: needs --prev-action-obs true (the penalty on "
                         "the action's change depends on the previous action, which the observation would then not "
                         "carry)")
    for flag, widths in (("--actor-hidden", cfg.td3.actor_hidden), ("--critic-hidden", cfg.td3.critic_hidden)):
        if not widths:
            raise ValueError(f"argument {flag}: expected at least one hidden layer width (1 to 4096), got none")


def make_trainer(cfg: TrainConfig) -> Trainer:
    """Build `init(key, cfg)`, `chunk(state, cfg) -> (state, metrics)` and `train(key, cfg) -> (state, metrics)`.

    Only the static fields of the `cfg` given here are used to shape the program; the traced values come from
    the `cfg` argument of each call.
    """
    validate(cfg)
    n_envs, n_steps = cfg.num_envs, cfg.chunk_steps
    ep_steps, warmup, n_upd = cfg.env.episode_steps, cfg.warmup_steps, cfg.updates_per_step
    obs_dim = envlib.obs_dim(cfg.env)
    v_reset = jax.vmap(envlib.reset, in_axes=(0, None))
    v_step = jax.vmap(envlib.step, in_axes=(0, 0, 0, None))

    def init(key, c: TrainConfig) -> TrainState:
        # The first vector step resets every environment (each episode starts with a reset), so the environments
        # are only shaped here, as zeros: drawing them would be thrown away, and would double the reset's compile.
        k_agent, k_env, k_run = jax.random.split(threefry.with_lowering(key, cfg.threefry), 3)
        shapes = jax.eval_shape(v_reset, jax.random.split(k_env, n_envs), c.env)
        obs, env_state = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        buf = buffer_init(cfg.buffer_size, obs_dim, ACT_DIM, obs.dtype, n_step=cfg.n_step > 1)
        window = nstep.window_init(cfg.n_step, n_envs, obs_dim, ACT_DIM, obs.dtype) if cfg.n_step > 1 else None
        return TrainState(td3_init(k_agent, c.td3, obs_dim, ACT_DIM), buf, env_state, obs,
                          jnp.zeros(n_envs, obs.dtype), k_run, jnp.zeros((), jnp.int32), window)

    def reset_where(mask, obs, env_state, key, c_env):
        """Environments where `mask` holds replaced by fresh ones (a `lax.cond`: no reset work when none is set)."""
        def fresh():
            new_obs, new_state = v_reset(jax.random.split(key, n_envs), c_env)
            pick = lambda n, o: jnp.where(mask.reshape(mask.shape + (1,) * (n.ndim - 1)), n, o)
            return pick(new_obs, obs), jax.tree.map(pick, new_state, env_state)

        return jax.lax.cond(jnp.any(mask), fresh, lambda: (obs, env_state))

    def updates(agent: TD3State, buf: ReplayBuffer, key, c: TD3Config, progress):
        def one(carry, k):
            agent = carry
            k_sample, k_update = jax.random.split(k)
            agent, m = td3_update(agent, buffer_sample(buf, k_sample, c.batch_size), k_update, c, progress)
            return agent, m

        agent, m = jax.lax.scan(one, agent, jax.random.split(key, n_upd))
        actor_steps = jnp.sum((agent.step - jnp.arange(n_upd)) % c.policy_delay == 0).astype(jnp.float32)
        sums = [jnp.sum(m[k]).astype(jnp.float32) for k in ("critic_loss", "actor_loss", "q_mean", "skipped")]
        return agent, (*sums, actor_steps)

    def no_updates(agent, buf, key, c, progress):
        z = jnp.zeros((), jnp.float32)
        return agent, (z, z, z, z, z)

    def vector_step(carry, _, c: TrainConfig):
        ts, stats = carry
        key, k_reset, k_act, k_warm, k_env, k_upd = jax.random.split(ts.key, 6)
        new_episode = ts.step % ep_steps == 0
        obs, env_state = jax.lax.cond(new_episode, lambda: v_reset(jax.random.split(k_reset, n_envs), c.env),
                                      lambda: (ts.obs, ts.env))
        ep_return = jnp.where(new_episode, 0.0, ts.ep_return)
        policy_action = explore(k_act, c.td3, ts.agent.actor_params, obs)
        if cfg.warmup_action == "uniform":
            warm_action = jax.random.uniform(k_warm, policy_action.shape, policy_action.dtype, -1.0, 1.0)
        else:
            warm_action = jnp.clip(c.td3.expl_noise * jax.random.normal(k_warm, policy_action.shape,
                                                                        policy_action.dtype), -1.0, 1.0)
        action = jnp.where(ts.step < warmup, warm_action, policy_action)
        next_obs, env_state, reward, terminated, truncated, info = v_step(jax.random.split(k_env, n_envs), env_state,
                                                                          action, c.env)
        finite = lambda x: jnp.all(jnp.isfinite(x), axis=-1)
        valid = info["valid"] & finite(obs) & finite(action) & finite(next_obs) & jnp.isfinite(reward)
        done = (ts.step + 1) % ep_steps == 0  # the common reset follows
        window = ts.window
        if cfg.n_step == 1:
            buf = buffer_add(ts.buffer, obs, action, reward, next_obs, terminated.astype(obs.dtype), valid)
        else:
            window, t, leave = nstep.window_push(window, obs, action, reward, next_obs, terminated,
                                                 terminated | truncated | done, valid, c.td3.gamma)
            buf = buffer_add(ts.buffer, t.obs, t.action, t.reward, t.next_obs, t.terminal, leave,
                             discount=t.discount, step_next_obs=t.step_next_obs)
        progress = ts.step.astype(jnp.float32) / cfg.total_steps  # of the budget, for the learning-rate schedule
        agent, (c_loss, a_loss, q, skipped, a_steps) = jax.lax.cond(ts.step >= warmup, updates, no_updates, ts.agent,
                                                                    buf, k_upd, c.td3, progress)
        if cfg.reset_diverged:  # the stored transition keeps its own next_obs; the next step starts afresh
            next_obs, env_state = reset_where(env_state.loop.diverged, next_obs, env_state,
                                              jax.random.fold_in(k_reset, 1), c.env)
        vf = valid.astype(jnp.float32)
        f32 = lambda x: x.astype(jnp.float32)  # the chunk statistics stay float32 whatever the simulation dtype
        ep_return = ep_return + jnp.where(valid, reward, 0.0)
        stats = Stats(
            reward=stats.reward + f32(jnp.sum(jnp.where(valid, reward, 0.0))),
            sq_err=stats.sq_err + f32(jnp.sum(jnp.where(valid[:, None], info["sq_err"], 0.0), axis=0)),
            transitions=stats.transitions + jnp.sum(vf),
            diverged=stats.diverged + jnp.sum(info["diverged"].astype(jnp.float32)),
            ep_return=stats.ep_return + f32(jnp.where(done, jnp.sum(ep_return), 0.0)),
            episodes=stats.episodes + jnp.where(done, float(n_envs), 0.0),
            critic_loss=stats.critic_loss + c_loss,
            actor_loss=stats.actor_loss + a_loss,
            q_mean=stats.q_mean + q,
            updates=stats.updates + jnp.where(ts.step >= warmup, float(n_upd), 0.0),
            actor_updates=stats.actor_updates + a_steps,
            skipped=stats.skipped + skipped,
        )
        ts = TrainState(agent, buf, env_state, next_obs, ep_return, key, ts.step + 1, window)
        return (ts, stats), None

    def chunk(ts: TrainState, c: TrainConfig):
        (ts, stats), _ = jax.lax.scan(lambda carry, x: vector_step(carry, x, c), (ts, _zero_stats()), None,
                                      length=n_steps)
        return ts, chunk_metrics(stats)

    def train(key, c: TrainConfig):
        ts = init(key, c)
        return jax.lax.scan(lambda s, _: chunk(s, c), ts, None, length=cfg.num_chunks)

    return Trainer(init, chunk, train)


@functools.lru_cache(maxsize=8)
def state_shapes(cfg: TrainConfig) -> TrainState:
    """The trainer's state for `cfg` as abstract shapes (`jax.eval_shape` of its init; nothing compiles), kept per
    config: every reader of a run folder checks its checkpoint against them."""
    return jax.eval_shape(make_trainer(cfg).init, jax.random.key(0), cfg)


def compile_trainer(trainer: Trainer, key, cfg: TrainConfig):
    """`trainer`'s init and chunk (its state donated) as compiled programs for `cfg`, loaded whole from the
    executable cache when there (`auvjax.programs`), else compiled side by side and stored; also the names of the
    programs that were compiled (empty on a full hit). On a hit the chunk's state shape is read off the loaded
    init, so nothing is traced."""
    init_program = programs.Program(trainer.init, (key, cfg))
    init = programs.load("trainer-init", init_program)
    state = init.out_info if init is not None else jax.eval_shape(trainer.init, key, cfg)
    todo = {"trainer-chunk": programs.Program(trainer.chunk, (state, cfg), (0,))}
    if init is None:
        todo["trainer-init"] = init_program
    got, compiled = programs.compile_programs(todo)
    return got.get("trainer-init", init), got["trainer-chunk"], compiled


def make_train(cfg: TrainConfig):
    """A pure `train(key) -> (final TrainState, per-chunk metrics)` for one fixed config (purejaxrl style)."""
    trainer = make_trainer(cfg)
    return lambda key: trainer.train(key, cfg)
