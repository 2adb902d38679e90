"""JAX's threefry hash lowered unrolled on the CPU, on request: the same random bits in fewer, faster kernels.

On XLA:CPU JAX lowers each threefry2x32 call (every `jax.random` draw, split and fold_in) as a while loop of five
iterations, to save compile time; on GPU and TPU it emits the 20 rounds inline. The trainer's chunk draws
dozens of times per vector step (exploration, target smoothing, the CAPS perturbation, buffer indices, resets),
and the unrolled form lets XLA fuse each draw with its neighbours (702 -> 472 kernels in the `paper` chunk) and
run the chunk faster (`experiments/bench_threefry.py` measures both side by side). The hash is the same function,
so every random bit is what the rolled loop gives (`tests/test_threefry.py`: the Random123 known answer, and
draws against the rolled loop's in a fresh process). The float work around the draws is fused differently,
though, so results move at float rounding: 1.1e-5 relative in a 16-rollout batch's MSE at XLA's default
optimisation level, and the 2-device split of `bench sim` drifted 5e-4 from one device at level 0. That is a
change of every reported figure's last digits, so it is not the default.

`use_unrolled_threefry()` registers JAX's own unrolled lowering rule for the CPU platform; importing auvjax calls
it when $AUVJAX_THREEFRY is `unrolled`, so it then holds in every program compiled in the process, the caller's
own included. It reaches into `jax._src`: where a JAX version no longer has the rule, it leaves JAX's lowering
as it is and returns False.
"""
from __future__ import annotations

import os

ENV = "AUVJAX_THREEFRY"  # `unrolled`: the unrolled lowering; anything else (the default): JAX's own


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


UNROLLED = os.environ.get(ENV, "").strip().lower() == "unrolled" and use_unrolled_threefry()
