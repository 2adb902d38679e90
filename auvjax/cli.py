"""Command-line plumbing: every config field becomes a flag with its help, default and allowed range.

Bad input ends with one line naming the flag and what is allowed, and exit code 2.
"""
from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from auvjax.config import apply_updates, config_fields


class UsageError(ValueError):
    """A bad command-line value; the message names the flag and what is allowed."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse that reports a bad flag in one line and exits 2."""

    def error(self, message):  # noqa: D401 - argparse hook
        """Print one line and exit 2."""
        self.exit(2, f"{self.prog}: error: {message}\n")


def flag_name(name: str) -> str:
    """Field name -> --flag-name."""
    return "--" + name.replace("_", "-")


def _describe_range(meta) -> str:
    fmt = lambda v: str(v) if isinstance(v, int) else f"{v:g}"
    low, high = meta.get("low"), meta.get("high")
    if low is not None and high is not None:
        return f"between {fmt(low)} and {fmt(high)}"
    if low is not None:
        return f">= {fmt(low)}"
    if high is not None:
        return f"<= {fmt(high)}"
    return "a number"


def _number(text: str, kind, meta):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'} "
                                         f"{_describe_range(meta)}, got {text!r}") from None
    if isinstance(value, float) and math.isnan(value):
        raise argparse.ArgumentTypeError(f"expected a number {_describe_range(meta)}, got nan")
    low, high = meta.get("low"), meta.get("high")
    if (low is not None and value < low) or (high is not None and value > high):
        raise argparse.ArgumentTypeError(f"must be {_describe_range(meta)}, got {text}")
    return value


def bounded(kind, low=None, high=None):
    """An argparse `type` accepting an int or float (`kind`) within [low, high], with a one-line error."""
    return lambda text: _number(text, kind, {"low": low, "high": high})


def value_parser(default, meta):
    """The argparse `type` for a config field with this default and metadata (bounds, choices, tuple length)."""
    if isinstance(default, bool):
        def parse_bool(text):
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off"):
                return False
            raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
        return parse_bool
    if isinstance(default, (int, float)):
        kind = type(default)
        return lambda text: _number(text, kind, meta)
    if isinstance(default, tuple):
        n = len(default)
        kind = int if all(isinstance(v, int) and not isinstance(v, bool) for v in default) else float

        def parse_tuple(text):
            parts = [p for p in text.split(",") if p.strip()]
            values = tuple(_number(p.strip(), kind, meta) for p in parts)
            if meta.get("any_length"):
                return values
            if len(values) == 1:
                return values * n
            if len(values) != n:
                raise argparse.ArgumentTypeError(f"expected 1 or {n} comma-separated values, got {len(values)}")
            return values
        return parse_tuple
    return str


def add_config_flags(parser: argparse.ArgumentParser, cfg, skip=()) -> None:
    """Add a flag for every leaf field of `cfg` (defaults and help from the config itself)."""
    for path, f, default in config_fields(cfg):
        if f.name in skip:
            continue
        meta = dict(f.metadata)
        if isinstance(default, tuple) and f.name.endswith("hidden"):
            meta["any_length"] = True
        shown = ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in default) \
            if isinstance(default, tuple) else default
        kind = "static" if not meta.get("pytree_node", True) else "traced"
        parser.add_argument(flag_name(f.name), dest="cfg__" + "__".join(path), default=None,
                            type=value_parser(default, meta), choices=meta.get("choices"),
                            metavar=None if meta.get("choices") else f.name.upper(),
                            help=f"{meta.get('help', '')} [{kind}; default: {shown}]")


def config_from_args(cfg, args: argparse.Namespace):
    """Return `cfg` with every flag the user gave applied."""
    updates: dict[tuple, Any] = {}
    for key, value in vars(args).items():
        if key.startswith("cfg__") and value is not None:
            updates[tuple(key[5:].split("__"))] = value
    return apply_updates(cfg, updates)


def fail(prog: str, message: str) -> None:
    """Print one usage-error line and exit 2."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def add_devices_flag(parser: argparse.ArgumentParser, default: int = 1) -> None:
    """Add `--devices K`: split the rollout batch over K devices (on a CPU, K devices of the host, one per core)."""
    parser.add_argument("--devices", type=bounded(int, 1, 4096), default=default, metavar="K",
                        help="split the rollouts over K devices (1 to 4096; on a CPU the host is split into K "
                             "devices, so K = the number of cores uses them all; results equal one device's to "
                             f"float rounding; the rollout count must be a multiple of K) [default: {default}]")


def devices_mesh(prog: str, count: int):
    """The batch mesh for `--devices count` (None for one device); call before any JAX operation."""
    from auvjax import sharding

    if count == 1:
        return None
    sharding.use_cpu_devices(count)
    try:
        return sharding.batch_mesh(count)
    except ValueError as err:
        fail(prog, f"argument --devices: {err}")
