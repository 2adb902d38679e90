"""auvjax: a pure-JAX, end-to-end vectorised TD3 compensator on top of backstepping AUV trajectory tracking."""
from auvjax import threefry  # first: registers the unrolled threefry lowering on the CPU (auvjax/threefry.py)
from auvjax.checkpoint import load_policy

__all__ = ["load_policy", "threefry"]
