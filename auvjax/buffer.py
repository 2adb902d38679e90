"""Device-resident replay ring buffer as a pytree: batched, maskable adds and uniform sampling."""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    """A (batch of) transition(s); `terminal` is 1.0 for a true termination (no bootstrap), else 0.0. For an m-step
    transition (n-step returns; else both None) `discount` is the bootstrap's factor gamma^m and `step_next_obs`
    the observation one step after `obs` (CAPS's temporal term)."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminal: jax.Array
    discount: jax.Array | None = None
    step_next_obs: jax.Array | None = None


@struct.dataclass
class ReplayBuffer:
    """Ring buffer of capacity C = obs.shape[0] (static through the array shapes).

    Time-limit truncations are stored with terminal=0 and the true final next_obs, so they bootstrap.
    `ptr` is the next row to write, `size` the number of filled rows (capped at C). With n-step returns (else
    None) `discount` holds each row's gamma^m and `step_next_obs` its one-step next observation.
    """

    obs: jax.Array  # (C, obs_dim)
    action: jax.Array  # (C, act_dim)
    reward: jax.Array  # (C,)
    next_obs: jax.Array  # (C, obs_dim)
    terminal: jax.Array  # (C,) float, 1.0 = true termination
    ptr: jax.Array  # int32 scalar
    size: jax.Array  # int32 scalar
    discount: jax.Array | None = None  # (C,) gamma^m of each m-step row
    step_next_obs: jax.Array | None = None  # (C, obs_dim)


def buffer_init(capacity: int, obs_dim: int, act_dim: int, dtype=jnp.float32, n_step: bool = False) -> ReplayBuffer:
    """An empty, zero-filled buffer of the given static capacity (with the n-step columns when `n_step`)."""
    return ReplayBuffer(
        obs=jnp.zeros((capacity, obs_dim), dtype),
        action=jnp.zeros((capacity, act_dim), dtype),
        reward=jnp.zeros((capacity,), dtype),
        next_obs=jnp.zeros((capacity, obs_dim), dtype),
        terminal=jnp.zeros((capacity,), dtype),
        ptr=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
        discount=jnp.zeros((capacity,), dtype) if n_step else None,
        step_next_obs=jnp.zeros((capacity, obs_dim), dtype) if n_step else None,
    )


def buffer_add(
    buf: ReplayBuffer,
    obs: jax.Array,
    action: jax.Array,
    reward: jax.Array,
    next_obs: jax.Array,
    terminal: jax.Array,
    valid: jax.Array | None = None,
    discount: jax.Array | None = None,
    step_next_obs: jax.Array | None = None,
) -> ReplayBuffer:
    """Write a batch of N <= C transitions at `ptr` with wrap-around; rows with valid=False are dropped; the n-step
    columns `discount` and `step_next_obs` are given exactly when the buffer holds them.

    Valid rows are first compacted to the front (stable, so their order is kept); only those are scattered to
    rows (ptr + i) % C, and ptr/size advance by their count. Invalid rows (e.g. NaN from a diverged rollout)
    never touch the buffer: their scatter index is out of range and dropped.
    """
    capacity = buf.reward.shape[0]
    n = reward.shape[0]
    if n > capacity:
        raise ValueError(f"cannot add {n} transitions to a buffer of capacity {capacity}")
    if (discount is None, step_next_obs is None) != (buf.discount is None,) * 2:
        raise ValueError("the n-step columns are given exactly when the buffer holds them")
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
        discount=None if discount is None else write(buf.discount, discount),
        step_next_obs=None if step_next_obs is None else write(buf.step_next_obs, step_next_obs),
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
        discount=None if buf.discount is None else buf.discount[idx],
        step_next_obs=None if buf.step_next_obs is None else buf.step_next_obs[idx],
    )
