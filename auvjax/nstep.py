"""n-step returns: a per-environment window of the last n - 1 steps that turns one-step transitions into n-step ones.

The transition that leaves the window at step t, from step t - m + 1 (m = n, or fewer when the episode ends within
the window), is (obs_{t-m+1}, a_{t-m+1}, sum_{i<m} gamma^i r_{t-m+1+i}, obs_{t+1}, terminated_t, gamma^m): its
critic target is R + gamma^m (1 - terminal) min Q'(obs_{t+1}, ...). When an episode ends (termination, time limit)
every pending step of that environment leaves at once with its shorter m; a step that is not stored (a frozen or
non-finite environment) drops the steps still pending, since none of them can be completed.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from auvjax.buffer import Transition


@struct.dataclass
class Window:
    """The n - 1 pending steps of each environment, newest first: row j started j + 1 steps ago (j + 1 rewards
    summed into `ret`); `live` is False for an empty row or one whose episode ended or stopped being stored."""

    obs: jax.Array  # (n - 1, N, obs_dim)
    step_next_obs: jax.Array  # (n - 1, N, obs_dim): the observation one step after `obs`
    action: jax.Array  # (n - 1, N, act_dim)
    ret: jax.Array  # (n - 1, N): discounted sum of the rewards since the row's step
    live: jax.Array  # (n - 1, N) bool


def window_init(n_step: int, n_envs: int, obs_dim: int, act_dim: int, dtype=jnp.float32) -> Window:
    """An empty window for `n_step` >= 2."""
    if n_step < 2:
        raise ValueError(f"a window needs n_step >= 2, got {n_step}")
    rows = n_step - 1
    return Window(jnp.zeros((rows, n_envs, obs_dim), dtype), jnp.zeros((rows, n_envs, obs_dim), dtype),
                  jnp.zeros((rows, n_envs, act_dim), dtype), jnp.zeros((rows, n_envs), dtype),
                  jnp.zeros((rows, n_envs), bool))


def window_push(win: Window, obs, action, reward, next_obs, terminated, ended, valid, gamma):
    """Add one vector step; return the new window, the n * N candidate n-step transitions (a flat `Transition`:
    reward the discounted sum, discount gamma^m, step_next_obs the one-step next observation) and the mask of those
    that leave the window now.

    `terminated`: true termination (no bootstrap); `ended`: the episode ends after this step (terminated or
    truncated); `valid`: the step is stored (a step that is not clears the environment's pending rows)."""
    n = win.ret.shape[0] + 1
    reward = reward.astype(win.ret.dtype)
    age = jnp.arange(1, n + 1)  # rewards summed, after this step, by each row: current first
    powers = jnp.asarray(gamma, win.ret.dtype) ** age.astype(win.ret.dtype)  # gamma^1 ... gamma^n
    obs_all = jnp.concatenate([obs[None], win.obs])
    step_next_all = jnp.concatenate([next_obs[None], win.step_next_obs])
    act_all = jnp.concatenate([action[None], win.action])
    ret_all = jnp.concatenate([reward[None], win.ret + powers[:-1, None] * reward[None]])
    live_all = jnp.concatenate([jnp.ones_like(win.live[:1]), win.live]) & valid[None]
    emit = live_all & ((age == n)[:, None] | ended[None])
    n_envs = reward.shape[0]
    flat = lambda x: x.reshape((n * n_envs,) + x.shape[2:])
    rows = Transition(obs=flat(obs_all), action=flat(act_all), reward=flat(ret_all),
                      next_obs=flat(jnp.broadcast_to(next_obs[None], (n,) + next_obs.shape)),
                      terminal=flat(jnp.broadcast_to(terminated.astype(win.ret.dtype)[None], (n, n_envs))),
                      discount=flat(jnp.broadcast_to(powers[:, None], (n, n_envs))), step_next_obs=flat(step_next_all))
    new = Window(obs_all[:-1], step_next_all[:-1], act_all[:-1], ret_all[:-1], live_all[:-1] & ~ended[None])
    return new, rows, flat(emit)
