"""The devices a sweep runs on: the host CPU split into devices (`--devices`), or several processes joined through
`jax.distributed` (`--distributed`), with a bounded wait for the coordinator.

Call `population_mesh` before any JAX operation; `everyone` lets all processes stop together when one refuses. A
coordinator that never answers, or processes that never all join, would make `jax.distributed.initialize` wait
and then abort the process from C++ (no Python exception); a watchdog thread ends the wait after
`--coordinator-timeout` seconds with one line and exit code 2 instead.
"""
from __future__ import annotations

import argparse
import os
import sys
import threading

import jax
import numpy as np

from auvjax import cli, sharding
from auvjax.sweep.spec import PROG

JAX_GRACE_S = 30  # jax's own initialization_timeout is this much longer, so the watchdog always speaks first


def _give_up(address: str, timeout: float, num_processes) -> None:
    n = f"all {num_processes} processes" if num_processes else "all processes"
    print(f"{PROG}: error: argument --coordinator-timeout: not {n} joined the coordinator at {address} within "
          f"{timeout:g} s (is it reachable from every host, and is the same command running with each --process-id "
          "from 0?)", file=sys.stderr, flush=True)
    os._exit(2)


def join(address: str | None, num_processes: int | None, process_id: int | None, timeout: float) -> None:
    """`jax.distributed.initialize` with CPU collectives over gloo, bounded by `timeout` seconds; a missing or
    unreachable coordinator is one line and exit 2."""
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # already the default of jax 0.10
    shown = address or os.environ.get("JAX_COORDINATOR_ADDRESS") or "the address the cluster gives"
    watchdog = threading.Timer(timeout, _give_up, (shown, timeout, num_processes))
    watchdog.daemon = True
    watchdog.start()
    try:
        jax.distributed.initialize(coordinator_address=address, num_processes=num_processes, process_id=process_id,
                                   initialization_timeout=int(timeout) + JAX_GRACE_S)
        jax.devices()  # the CPU client exchanges its topology with every process here
    except (ValueError, TypeError, RuntimeError) as err:
        watchdog.cancel()
        reason = (str(err).strip().splitlines() or [type(err).__name__])[0].rstrip(".")
        cli.fail(PROG, f"argument --distributed: {reason}: give --coordinator-address HOST:PORT --num-processes N "
                       "--process-id I, set JAX_COORDINATOR_ADDRESS, or run under SLURM or Open MPI")
    watchdog.cancel()


def population_mesh(args: argparse.Namespace):
    """The population mesh: every process's devices with --distributed, else the first --devices K devices (on a
    CPU the host split into K devices; default: one per core)."""
    if args.distributed:
        join(args.coordinator_address, args.num_processes, args.process_id, args.coordinator_timeout)
        return sharding.population_mesh()
    count = cli.split_devices(PROG, args.devices, adapt=False)
    return sharding.population_mesh(jax.devices()[:count])


def everyone(ok: bool) -> bool:
    """Whether `ok` holds on every process (an all-gather when there are several)."""
    if jax.process_count() == 1:
        return ok
    from jax.experimental import multihost_utils

    return bool(np.all(multihost_utils.process_allgather(np.int32(ok))))
