"""auvjax: a pure-JAX, end-to-end vectorised TD3 compensator on top of backstepping AUV trajectory tracking."""
from auvjax import threefry  # first: the unrolled threefry lowering when $AUVJAX_THREEFRY asks (auvjax/threefry.py)
from auvjax.checkpoint import load_policy

__all__ = ["load_policy", "threefry"]
