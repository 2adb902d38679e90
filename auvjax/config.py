"""Config building blocks: fields that carry help text, a static/traced split and bounds for the CLI."""
from __future__ import annotations

from typing import Any, Sequence

from flax import struct


def field(
    default: Any,
    help: str,
    *,
    static: bool = False,
    choices: Sequence[str] | None = None,
    low: float | None = None,
    high: float | None = None,
    flag: bool = True,
):
    """A config field: `static` ones shape the compiled program, the others are traced (a sweep may vmap them).

    `low`/`high` bound numeric values (inclusive), `choices` lists allowed strings; the CLI enforces both.
    `flag=False` keeps the field out of the command line.
    """
    meta = {"help": help, "choices": tuple(choices) if choices else None, "low": low, "high": high, "flag": flag}
    return struct.field(pytree_node=not static, default=default, metadata=meta)

