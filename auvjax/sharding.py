"""Population sharding: one mesh axis over every visible device, members padded to a multiple of its size.

`population_mesh()` is a 1-D `jax.sharding.Mesh` named `pop` over `jax.devices()` (all processes' devices after
`jax.distributed.initialize()`), so the same code runs on one CPU, several GPUs or several hosts. A vmapped
population function is wrapped in `jax.shard_map` with the population axis split over `pop`: every device runs the
same vmapped program on its own block of members and no data crosses devices. Arrays enter the mesh through
`put` (`jax.make_array_from_callback`, which works with several processes) and leave through `to_host`
(`process_allgather` when there are several processes).

Not done: sharding the environment batch of a single member over devices (a one-member sweep is padded to one
copy per device instead; the copies are dropped from the outputs).
"""
from __future__ import annotations

import math
import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "pop"


def population_mesh(devices=None) -> Mesh:
    """A 1-D mesh named `pop` over `devices` (default: every device of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (AXIS,))


def padded_size(n: int, mesh: Mesh) -> int:
    """The smallest multiple of the mesh size that holds n members."""
    d = mesh.size
    return max(1, math.ceil(n / d)) * d


def pad_list(items: list, size: int) -> list:
    """`items` followed by copies of its last element up to `size` (padding members that are dropped later)."""
    if not items:
        raise ValueError("cannot pad an empty population")
    return list(items) + [items[-1]] * (size - len(items))


def spec(axis_batched: bool) -> PartitionSpec:
    """P('pop') for an array with the population on its leading axis, P() for a replicated one."""
    return PartitionSpec(AXIS) if axis_batched else PartitionSpec()


def put(tree, mesh: Mesh, specs=None):
    """Host numpy leaves -> global jax.Arrays laid out by `specs` (default: every leaf split on axis 0).

    Every process must pass the same values (the population is built deterministically on each host).
    """
    leaves, treedef = jax.tree.flatten(tree)
    spec_leaves = [spec(True)] * len(leaves) if specs is None else treedef.flatten_up_to(specs)
    out = []
    for x, s in zip(leaves, spec_leaves):
        x = np.asarray(x)
        sharding = NamedSharding(mesh, s)
        out.append(jax.make_array_from_callback(x.shape, sharding, lambda idx, x=x: x[idx]))
    return treedef.unflatten(out)


def to_host(tree):
    """Global arrays -> numpy on every process (an all-gather across processes when there are several)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


def host_memory_bytes() -> int:
    """Memory available to this process on the host: MemAvailable, else free pages from os.sysconf."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    page = os.sysconf("SC_PAGE_SIZE")
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * page
    except (ValueError, OSError):
        return os.sysconf("SC_PHYS_PAGES") * page


def device_memory_bytes(device) -> int | None:
    """The allocator limit of an accelerator (memory_stats()['bytes_limit']), None where unknown (e.g. CPU)."""
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001 - backends without memory stats
        return None
    if not stats or "bytes_limit" not in stats:
        return None
    return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
