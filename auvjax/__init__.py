"""auvjax: a pure-JAX, end-to-end vectorised TD3 compensator on top of backstepping AUV trajectory tracking."""
from auvjax.checkpoint import load_policy

__all__ = ["load_policy"]
