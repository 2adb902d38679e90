"""The threefry2x32 hash unrolled and fenced, as a JAX PRNG implementation: the same random bits as JAX's
`threefry2x32` keys, in fewer and faster kernels on the CPU.

On XLA:CPU JAX lowers every threefry call (each `jax.random` draw, split and fold_in) as a while loop of five
iterations; the trainer's chunk makes dozens of them per vector step. `UNROLLED` computes the same hash (20 rounds,
written out; the Random123 known answer) with the same counters as JAX's partitionable threefry, so a key of it
gives, bit for bit, every draw a `threefry2x32` key with the same key data gives (`tests/test_threefry.py`). Its
two output words pass through `lax.optimization_barrier`: XLA then fuses the float work that consumes the bits
(uniform, normal, ...) as it does after the loop, and not into the integer hash.

That fence keeps the float results the same in most programs but not in all. The fusion of a program's float work
can still shift with the loop gone, and a result then moves at rounding. The trainer's chunk of the `paper`,
`paper-td3`, `paper-state` and `tiny` presets keeps its state bits. The `paths` and `realistic` presets' chunks do
not: the drawn zig-zag's heading rate comes out one ulp apart at a reset. So the choice is a static training field
(`TrainConfig.threefry`, `with_lowering`). It applies to the trainer's key only: the evaluation streams
(`auvjax.streams`) stay JAX's threefry keys, whatever the field. `keys_as_data` and `data_as_keys` carry a train
state's keys, of either implementation, through a save (checkpoints, the sweep's host copies) and back.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import random as jex_random

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))  # threefry2x32's rotation schedule, alternating every 4 rounds
_PARITY = np.uint32(0x1BD11BDA)  # the key schedule's constant (Threefish)


def _rotl(v, r: int):
    return (v << np.uint32(r)) | (v >> np.uint32(32 - r))


def hash_2x32(k1, k2, x1, x2):
    """threefry2x32 (20 rounds) of the counter words (x1, x2) under the key words (k1, k2), all uint32: the pair of
    output words, each behind an optimisation barrier. Its ops are named under `threefry2x32_unrolled` (so a
    profile can tell the hash from the work around it)."""
    with jax.named_scope("threefry2x32_unrolled"):
        ks = (k1, k2, k1 ^ k2 ^ _PARITY)
        x1, x2 = x1 + ks[0], x2 + ks[1]
        for i in range(5):  # five groups of four rounds, each followed by a key injection
            for r in _ROTATIONS[i % 2]:
                x1 = x1 + x2
                x2 = _rotl(x2, r) ^ x1
            x1 = x1 + ks[(i + 1) % 3]
            x2 = x2 + ks[(i + 2) % 3] + np.uint32(i + 1)
        return lax.optimization_barrier((x1, x2))


def _counters(shape: tuple[int, ...]):
    """JAX's partitionable counters for `shape`: the row-major index as (high, low) uint32 words."""
    if not jax.config.jax_threefry_partitionable:
        raise ValueError("the unrolled threefry implements jax_threefry_partitionable=True (JAX's default) only")
    size = math.prod(shape)
    if size >= 1 << 32:
        raise ValueError(f"the unrolled threefry draws fewer than 2^32 numbers per call, got shape {shape}")
    return jnp.zeros(shape, jnp.uint32), lax.iota(jnp.uint32, size).reshape(shape)


def _hashed_counters(key, shape):
    """The hash of `shape`'s counters under `key`: the two words split and random_bits are made of."""
    return hash_2x32(key[0], key[1], *_counters(tuple(shape)))


def _split(key, shape):
    b1, b2 = _hashed_counters(key, shape)
    return jnp.stack([b1, b2], axis=b1.ndim)


def _fold_in(key, data):
    count = jex_random.threefry_prng_impl.seed(jnp.asarray(data, jnp.uint32))
    b1, b2 = hash_2x32(key[0], key[1], count[:1], count[1:])
    return jnp.concatenate([b1, b2])


def _random_bits(key, bit_width: int, shape):
    b1, b2 = _hashed_counters(key, shape)
    dtype = {8: jnp.uint8, 16: jnp.uint16, 32: jnp.uint32, 64: jnp.uint64}[bit_width]
    if bit_width == 64:
        return (b1.astype(dtype) << dtype(32)) | b2.astype(dtype)
    return (b1 ^ b2).astype(dtype)


UNROLLED = jex_random.define_prng_impl(key_shape=(2,), seed=jex_random.threefry_prng_impl.seed, split=_split,
                                       random_bits=_random_bits, fold_in=_fold_in, name="threefry2x32_unrolled",
                                       tag="fry_u")
"""The unrolled, fenced threefry2x32 as a PRNG implementation (`jax.random.key(seed, impl=UNROLLED)`)."""
IMPLEMENTATIONS = {"unrolled": UNROLLED, "rolled": "threefry2x32"}  # TrainConfig.threefry -> the keys' implementation
LOWERINGS = tuple(IMPLEMENTATIONS)


def with_lowering(key: jax.Array, lowering: str) -> jax.Array:
    """`key`'s data as a key of the chosen threefry implementation: `UNROLLED`, or JAX's `threefry2x32` (rolled on
    the CPU); the same random bits either way."""
    if lowering not in IMPLEMENTATIONS:
        raise ValueError(f"threefry must be one of {LOWERINGS}, got {lowering!r}")
    return jax.random.wrap_key_data(jax.random.key_data(key), impl=IMPLEMENTATIONS[lowering])


def is_key(x) -> bool:
    """True for a typed PRNG key array, or its `jax.eval_shape`, of any implementation."""
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def keys_as_data(tree):
    """`tree` with every typed key as its raw uint32 key data (an abstract key as abstract data); other leaves as
    they are: how a train state is saved, hashed or compared."""
    def data(x):
        if not is_key(x):
            return x
        return jax.eval_shape(jax.random.key_data, x) if isinstance(x, jax.ShapeDtypeStruct) else jax.random.key_data(x)
    return jax.tree.map(data, tree)


def data_as_keys(tree, template):
    """`tree` (`keys_as_data` of a state shaped as `template`) as arrays, the leaves where `template` holds keys as
    keys of the template's implementation (`wrap_like`): how a saved train state comes back."""
    return jax.tree.map(lambda t, x: wrap_like(jnp.asarray(x), t) if is_key(t) else jnp.asarray(x), template, tree)


def wrap_like(data, template) -> jax.Array:
    """Raw key data (uint32) as keys of `template`'s implementation, `UNROLLED` or JAX's threefry2x32 (`template`: a
    key array or its `jax.eval_shape`): how a saved train state gets its key back."""
    for impl in IMPLEMENTATIONS.values():
        if jax.eval_shape(lambda: jax.random.key(0, impl=impl)).dtype == template.dtype:
            return jax.random.wrap_key_data(data, impl=impl)
    raise ValueError(f"keys of type {template.dtype} are of neither threefry implementation")
