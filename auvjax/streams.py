"""Three disjoint PRNG key streams per seed: `train` (training draws), `validation` (anything that chooses:
stopping, a preset, gains, a sweep's winner) and `test` (reported only, never chosen on).

Each stream is the seed's key folded with its own constant, so no two (seed, stream) pairs share a key and the
scenarios one stream draws never coincide with another's.
"""
from __future__ import annotations

import jax

STREAMS = {"train": 0x7A1_0001, "validation": 0x7A1_0002, "test": 0x7A1_0003}


def stream_key(seed: int, stream: str) -> jax.Array:
    """The key of `stream` ("train", "validation" or "test") for `seed`."""
    if stream not in STREAMS:
        raise ValueError(f"stream must be one of {tuple(STREAMS)}, got {stream!r}")
    return jax.random.fold_in(jax.random.key(seed), STREAMS[stream])
