"""Device-resident replay ring buffer as a pytree: batched, maskable adds and uniform sampling."""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    """A (batch of) transition(s); `terminal` is 1.0 for a true termination (no bootstrap), else 0.0."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminal: jax.Array


@struct.dataclass
class ReplayBuffer:
    """Ring buffer of capacity C = obs.shape[0] (static through the array shapes).

    Time-limit truncations are stored with terminal=0 and the true final next_obs, so they bootstrap.
    `ptr` is the next row to write, `size` the number of filled rows (capped at C).
    """

    obs: jax.Array  # (C, obs_dim)
    action: jax.Array  # (C, act_dim)
    reward: jax.Array  # (C,)
    next_obs: jax.Array  # (C, obs_dim)
    terminal: jax.Array  # (C,) float, 1.0 = true termination
    ptr: jax.Array  # int32 scalar
    size: jax.Array  # int32 scalar


def buffer_init(capacity: int, obs_dim: int, act_dim: int, dtype=jnp.float32) -> ReplayBuffer:
    """An empty, zero-filled buffer of the given static capacity."""
    return ReplayBuffer(
        obs=jnp.zeros((capacity, obs_dim), dtype),
        action=jnp.zeros((capacity, act_dim), dtype),
        reward=jnp.zeros((capacity,), dtype),
        next_obs=jnp.zeros((capacity, obs_dim), dtype),
        terminal=jnp.zeros((capacity,), dtype),
        ptr=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
    )


def buffer_add(
    buf: ReplayBuffer,
    obs: jax.Array,
    action: jax.Array,
    reward: jax.Array,
    next_obs: jax.Array,
    terminal: jax.Array,
    valid: jax.Array | None = None,
) -> ReplayBuffer:
    """Write a batch of N <= C transitions at `ptr` with wrap-around; rows with valid=False are dropped.

    Valid rows are first compacted to the front (stable, so their order is kept); only those are scattered to
    rows (ptr + i) % C, and ptr/size advance by their count. Invalid rows (e.g. NaN from a diverged rollout)
    never touch the buffer: their scatter index is out of range and dropped.
    """
    capacity = buf.reward.shape[0]
    n = reward.shape[0]
    if n > capacity:
        raise ValueError(f"cannot add {n} transitions to a buffer of capacity {capacity}")
    valid = jnp.ones((n,), bool) if valid is None else jnp.asarray(valid, bool)
    order = jnp.argsort(jnp.logical_not(valid), stable=True)  # valid rows first, in original order
    n_valid = jnp.sum(valid, dtype=jnp.int32)
    i = jnp.arange(n, dtype=jnp.int32)
    rows = jnp.where(i < n_valid, (buf.ptr + i) % capacity, capacity)  # index C = dropped

    def write(dst, src):
        return dst.at[rows].set(jnp.asarray(src, dst.dtype)[order], mode="drop")

    return buf.replace(
        obs=write(buf.obs, obs),
        action=write(buf.action, action),
        reward=write(buf.reward, reward),
        next_obs=write(buf.next_obs, next_obs),
        terminal=write(buf.terminal, terminal),
        ptr=(buf.ptr + n_valid) % capacity,
        size=jnp.minimum(buf.size + n_valid, capacity),
    )


def buffer_sample(buf: ReplayBuffer, key: jax.Array, batch_size: int) -> Transition:
    """Draw `batch_size` transitions uniformly (with replacement) from the filled rows [0, size); needs size > 0."""
    idx = jax.random.randint(key, (batch_size,), 0, buf.size)
    return Transition(
        obs=buf.obs[idx],
        action=buf.action[idx],
        reward=buf.reward[idx],
        next_obs=buf.next_obs[idx],
        terminal=buf.terminal[idx],
    )
