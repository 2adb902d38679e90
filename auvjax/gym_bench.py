"""Throughput of `auvjax.gym.AuvVectorEnv` against the raw jitted env: `python -m auvjax.gym_bench [--num-envs 64]
[--steps 2000] [--preset paper] [--json PATH]`.

Three ways to step the same `num_envs` environments with zero actions, in vector steps per second, each the best
of five timed runs after a warm-up call (compilation excluded; on a shared machine the best is the least
disturbed): `scan` (auvjax.env.step vmapped and scanned: the whole run one device call, as the trainer steps),
`jit` (the vmapped step and its key split jitted as one program, called once per vector step from Python, arrays
kept on the device) and `gym` (`AuvVectorEnv.step`: NumPy actions in, NumPy observations, rewards and infos out,
with same-step autoreset). Prints one line per way and, with --json, writes them there.
"""
from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import cli
from auvjax import env as envlib


def _rate(run, steps: int, repeats: int = 5) -> float:
    """Vector steps per second of `run()` (which takes `steps` vector steps): the best of `repeats` timed calls
    after one warm-up call (on a shared machine the best is the least disturbed)."""
    run()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t)
    return steps / best


def measure(env_cfg: envlib.EnvConfig, num_envs: int, steps: int) -> dict:
    """{"scan", "jit", "gym": vector steps per second} for `steps` vector steps of `num_envs` environments."""
    from auvjax.gym import AuvVectorEnv

    v_reset = jax.jit(jax.vmap(envlib.reset, in_axes=(0, None)))
    v_step = jax.vmap(envlib.step, in_axes=(0, 0, 0, None))
    keys = jax.random.split(jax.random.key(0), num_envs)
    _, state0 = v_reset(keys, env_cfg)
    action = jnp.zeros((num_envs, 3), state0.meas.nu.dtype)

    @jax.jit
    def scanned(state):
        def one(s, k):
            return v_step(jax.random.split(k, num_envs), s, action, env_cfg)[1], None
        return jax.lax.scan(one, state, jax.random.split(jax.random.key(1), steps))[0]

    @jax.jit
    def stepped(key, state):
        key, k = jax.random.split(key)
        return key, v_step(jax.random.split(k, num_envs), state, action, env_cfg)[1]

    def jit_loop():
        key, state = jax.random.key(1), state0
        for _ in range(steps):
            key, state = stepped(key, state)
        jax.block_until_ready(state)

    venv = AuvVectorEnv(num_envs, config=env_cfg)
    zeros = np.zeros((num_envs, 3), np.dtype(env_cfg.sim.dtype))

    def gym_loop():
        venv.reset(seed=0)
        for _ in range(steps):
            venv.step(zeros)

    return {"scan": _rate(lambda: jax.block_until_ready(scanned(state0)), steps), "jit": _rate(jit_loop, steps),
            "gym": _rate(gym_loop, steps)}


def add_gym_arguments(p) -> None:
    """The flags of `python -m auvjax.bench gym` (and of `python -m auvjax.gym_bench`)."""
    from auvjax.presets import PRESETS

    p.add_argument("--num-envs", type=cli.bounded(int, 1, 1 << 16), default=64, help="environments [default: 64]")
    p.add_argument("--steps", type=cli.bounded(int, 1, 10**6), default=2000,
                   help="vector steps per timed run (the horizon's time limit resets them in gym) [default: 2000]")
    p.add_argument("--preset", default="paper", choices=sorted(PRESETS), help="whose environment [default: paper]")
    p.add_argument("--json", default=None, metavar="PATH", help="also write the figures to this JSON file")


def run_gym(args, prog: str = "python -m auvjax.bench gym") -> int:
    """Measure and print the three rates (and write --json, with its provenance)."""
    from auvjax.bench.report import environment, write_json
    from auvjax.presets import preset_config

    try:
        import auvjax.gym  # noqa: F401
    except ImportError as err:
        cli.fail(prog, f"needs the optional extra gym (pip install -e \".[gym]\"): {err}")
    out = cli.output_file(prog, "--json", args.json) if args.json else None
    rates = measure(preset_config(args.preset).env, args.num_envs, args.steps)
    for name, rate in rates.items():
        print(f"{name:5s} {rate:12.1f} vector steps/s  {rate * args.num_envs:12.0f} env steps/s  "
              f"({rates['jit'] / rate:.2f}x the jitted step's time)")
    if out is not None:
        write_json(out, {"num_envs": args.num_envs, "steps": args.steps, "preset": args.preset,
                         "vector_steps_per_s": rates, "environment": environment()})
    return 0


def main(argv=None) -> int:
    """CLI entry point (the same as `python -m auvjax.bench gym`)."""
    p = cli.ArgumentParser(prog="python -m auvjax.gym_bench", description=__doc__.splitlines()[0])
    add_gym_arguments(p)
    return run_gym(p.parse_args(sys.argv[1:] if argv is None else argv), p.prog)


if __name__ == "__main__":
    raise SystemExit(main())
