"""auvjax: a pure-JAX, end-to-end vectorised TD3 compensator on top of backstepping AUV trajectory tracking."""
import sys

from auvjax import entry

if sys.argv[:1] == ["-m"]:  # `python -m auvjax.<tool>` imports this package first: check before JAX is imported
    entry.prepare_cli()

__all__ = ["load_policy"]


def __getattr__(name):
    """`auvjax.load_policy`, imported on first use (importing the package does not import JAX)."""
    if name == "load_policy":
        from auvjax.checkpoint import load_policy

        return load_policy
    raise AttributeError(f"module 'auvjax' has no attribute {name!r}")
