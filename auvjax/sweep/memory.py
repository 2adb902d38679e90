"""Memory planning: what one member holds, what the devices have, and the refusal of a population that won't fit.

The estimate is the state kept between chunks (each chunk donates its input state); XLA's temporaries within a
chunk come on top.
"""
from __future__ import annotations

import jax
import numpy as np

from auvjax import cli, sharding, threefry
from auvjax.sweep.members import Member, programs
from auvjax.trainer import TrainConfig, state_shapes


def nbytes(shape) -> int:
    """Bytes of the arrays of a pytree (concrete or `jax.eval_shape`'s), PRNG keys as their 8 bytes of data."""
    total = 0
    for x in jax.tree.leaves(shape):
        size = int(np.prod(x.shape)) if x.shape else 1
        total += size * (8 if threefry.is_key(x) else x.dtype.itemsize)
    return total


def member_memory(cfg: TrainConfig) -> dict:
    """Bytes one member holds: its replay buffer's rows and the rest of the train state (both from eval_shape)."""
    state = state_shapes(cfg)
    buffer = nbytes(state.buffer.replace(ptr=None, size=None))  # the rows; the two counters count as state
    rest = nbytes(state.replace(buffer=None))
    return {"buffer": buffer, "state": rest, "total": buffer + rest}


def _on_accelerator(mesh) -> bool:
    return next(iter(mesh.devices.flat)).platform != "cpu"


def available_memory(mesh, max_memory_gb: float | None = None) -> tuple[int, str]:
    """(bytes, where): per accelerator device (the smallest bytes_limit), or this host's memory on CPU."""
    if max_memory_gb is not None:
        where = "per device" if _on_accelerator(mesh) else "on this host"
        return int(max_memory_gb * 1e9), f"{where} (--max-memory-gb)"
    if _on_accelerator(mesh):
        local = [d for d in mesh.devices.flat if d.process_index == jax.process_index()]
        limits = [sharding.device_memory_bytes(d) for d in local]
        if all(v is not None for v in limits):
            return min(limits), f"per {local[0].platform} device"
    return sharding.host_memory_bytes(), "on this host"


def plan_sizes(plan: list[list[Member]], mesh) -> dict[int, int]:
    """Padded population size per static group: programs of one group share it, hence one compilation."""
    sizes: dict[int, int] = {}
    for p in plan:
        sizes[p[0].group] = max(sizes.get(p[0].group, 0), sharding.padded_size(len(p), mesh))
    return sizes


_MEMORY: dict = {}


def check_memory(plan: list[tuple[TrainConfig, int]], mesh, max_memory_gb: float | None = None) -> dict:
    """Refuse (UsageError) when a program's population would not fit; returns the estimate of the largest one.

    `plan` lists (static config, padded members) per program. On CPU all local devices share the host memory.
    """
    avail, where = available_memory(mesh, max_memory_gb)
    local = sum(1 for d in mesh.devices.flat if d.process_index == jax.process_index())
    worst: dict = {}
    for cfg, size in plan:
        if cfg not in _MEMORY:
            _MEMORY[cfg] = member_memory(cfg)
        mem = _MEMORY[cfg]
        held = size // mesh.size * (1 if _on_accelerator(mesh) else local)
        need = held * mem["total"]
        if not worst or need > worst["need"]:
            worst = {"need": need, "members": size, "held": held, "available": avail, "where": where, **mem}
        if need > avail:
            fit = int(avail // mem["total"])
            total_fit = fit * (mesh.size if _on_accelerator(mesh) else jax.process_count())
            hint = (f"run fewer members per program (--members-per-program {total_fit} or less) or use a smaller "
                    f"--buffer-size" if total_fit >= 1 else
                    f"use a smaller --buffer-size (one member alone needs {gb(mem['total'])})")
            raise cli.UsageError(
                f"the population needs ~{gb(need)} {where.split(' (')[0]} ({held} members x {mb(mem['total'])}: "
                f"replay buffer {mb(mem['buffer'])} + state {mb(mem['state'])}) but {gb(avail)} is available "
                f"{where}; {hint}")
    return worst


def check_population(members: list[Member], members_per_program: int | None, mesh,
                     max_memory_gb: float | None = None) -> dict:
    """`check_memory` of the programs the members make; the estimate of the largest adds `programs` (how many)."""
    plan = programs(members, members_per_program)
    sizes = plan_sizes(plan, mesh)
    return {**check_memory([(p[0].cfg, sizes[p[0].group]) for p in plan], mesh, max_memory_gb),
            "programs": len(plan)}


def gb(b) -> str:
    """Bytes as GB text."""
    return f"{b / 1e9:.3g} GB"


def mb(b) -> str:
    """Bytes as MB text."""
    return f"{b / 1e6:.3g} MB"
