"""JAX's threefry hash lowered unrolled on the CPU as well: the same random bits, fewer and faster kernels.

On XLA:CPU JAX lowers each threefry2x32 call (every `jax.random` draw, split and fold_in) as a while loop of five
iterations, to save compile time; on GPU and TPU it emits the 20 rounds inline. The trainer's chunk draws
dozens of times per vector step (exploration, target smoothing, the CAPS perturbation, buffer indices, resets),
and the unrolled form lets XLA fuse each draw into fewer kernels (702 -> 472 in the `paper` chunk) and run the
chunk faster (`experiments/bench_threefry.py` measures both side by side). The hash is the same function, so
every draw, and every result, is bit for bit what the rolled loop gives (`tests/test_threefry.py` checks the
Random123 known answer and a training chunk against the rolled loop's, in a fresh process).

`use_unrolled_threefry()` registers JAX's own unrolled lowering rule for the CPU platform; importing auvjax calls
it (unless $AUVJAX_THREEFRY is `rolled`), so it holds in every program compiled in this process, the caller's own
included. It reaches into `jax._src`: where a JAX version no longer has the rule, it leaves JAX's lowering as it
is and returns False.
"""
from __future__ import annotations

import os

ENV = "AUVJAX_THREEFRY"  # `rolled` keeps JAX's own CPU lowering (for the benchmark); anything else: unrolled


def use_unrolled_threefry() -> bool:
    """Lower threefry2x32 unrolled on the CPU (JAX's GPU/TPU rule, the same bits); False where JAX lacks it."""
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32 as tf

        rule = tf._threefry2x32_lowering_rule
        primitive = tf.threefry2x32_p
    except (ImportError, AttributeError):
        return False
    mlir.register_lowering(primitive, rule, platform="cpu")
    return True


UNROLLED = os.environ.get(ENV, "").strip().lower() != "rolled" and use_unrolled_threefry()
