"""Device meshes: a sweep's population (members padded to a multiple of the devices) or one simulation's rollouts.

`population_mesh()` is a 1-D `jax.sharding.Mesh` named `pop` over `jax.devices()` (all processes' devices after
`jax.distributed.initialize()`), so the same code runs on one CPU, several GPUs or several hosts. A vmapped
population function is wrapped in `jax.shard_map` with the population axis split over `pop`: every device runs the
same vmapped program on its own block of members and no data crosses devices. Arrays enter the mesh through
`put` (`jax.make_array_from_callback`, which works with several processes) and leave through `to_host`
(`process_allgather` when there are several processes).

The rollouts of one simulation are split the other way: `batch_mesh()` is a 1-D mesh named `batch`, and
`constrain_batch` lays every batched array (batch on the last axis) out in blocks over it, so `rollout.make_rollout`
runs each device's block of rollouts through the same compiled scan (GSPMD partitions it). The results are those
of one device to float rounding (XLA may fuse and reduce a block's loop differently from the whole batch's). On a
CPU, `use_cpu_devices(k)` first splits the host into k devices, one per core.

Not done: sharding the environment batch of a single training member over devices (a one-member sweep is padded
to one copy per device instead; the copies are dropped from the outputs).
"""
from __future__ import annotations

import math
import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "pop"
BATCH = "batch"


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


def host_cores() -> int:
    """The CPU cores this process may run on (its affinity mask), the default CPU device split."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def use_cpu_devices(count: int) -> None:
    """Split the host CPU into `count` JAX devices; call before the first JAX operation (GPUs are unaffected)."""
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:
        raise RuntimeError("use_cpu_devices must be called before the first JAX operation (JAX is already "
                           "initialised); or set XLA_FLAGS=--xla_force_host_platform_device_count=K") from None


def batch_mesh(num_devices: int | None = None) -> Mesh:
    """A 1-D mesh named `batch` over the first `num_devices` devices (default: all) to split rollouts over."""
    devices = jax.devices()
    if num_devices is not None:
        if not 1 <= num_devices <= len(devices):
            raise ValueError(f"must be between 1 and {len(devices)} (the visible {jax.default_backend()} devices), "
                             f"got {num_devices}")
        devices = devices[:num_devices]
    return Mesh(np.asarray(devices), (BATCH,))


def largest_divisor(n: int, cap: int) -> int:
    """The largest divisor of n that is at most cap (at least 1)."""
    return max(k for k in range(1, max(1, min(n, cap)) + 1) if n % k == 0)


def rollout_mesh(num_rollouts: int, devices: int) -> Mesh | None:
    """A batch mesh for `num_rollouts` rollouts over the largest number of the first `devices` devices that divides
    it (`rollout.make_rollout` needs a multiple of the mesh size); None when that is one device."""
    count = largest_divisor(num_rollouts, devices)
    return None if count == 1 else batch_mesh(count)


def constrain_batch(tree, mesh: Mesh | None):
    """Lay every leaf of rank >= 1 out split along its last (batch) axis over `mesh`; scalars stay replicated."""
    if mesh is None:
        return tree

    def constrain(x):
        if x.ndim == 0:
            return x
        return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, PartitionSpec(*(None,) * (x.ndim - 1), BATCH)))

    return jax.tree.map(constrain, tree)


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
