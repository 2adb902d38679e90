"""Command-line plumbing: every config field becomes a flag with its help, default and allowed range.

Bad input ends with one line naming the flag and what is allowed, and exit code 2. The same holds for outputs:
`output_dir`/`output_file` check that `--out` can be written before any work, and `writing` turns a write that
fails at the end into one line (exit 2; exit 1 for a disk that filled up meanwhile). `split_devices` splits the
host into devices (`--devices`), and `use_compile_cache` turns on the persistent compilation cache
(`--compile-cache`, `AUVJAX_COMPILE_CACHE`).
"""
from __future__ import annotations

import argparse
import contextlib
import errno
import math
import os
import sys
from pathlib import Path
from typing import Any, Iterable

from auvjax import files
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


def refuse_ignored(prog: str, args: argparse.Namespace, ignored: dict[str, str]) -> None:
    """Exit 2 with one line for the first config flag the user gave whose field is in `ignored` (field name ->
    why it has no effect): a flag that would be silently ignored."""
    for key, value in vars(args).items():
        name = key.split("__")[-1]
        if key.startswith("cfg__") and value is not None and name in ignored:
            fail(prog, f"argument {flag_name(name)}: has no effect here ({ignored[name]})")


def fail(prog: str, message: str) -> None:
    """Print one usage-error line and exit 2."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


# --- outputs ------------------------------------------------------------------------------------------------------

def _checked(prog: str, flag: str, path, check) -> Path:
    text = "" if path is None else str(path)
    if not text.strip():
        fail(prog, f"argument {flag}: expected a path, got {text!r}")
    path = Path(text).expanduser()
    try:
        check(path.absolute())  # absolute: files.ensure_dir takes the current folder, Path("."), for an empty path
    except files.OutputError as err:
        fail(prog, f"argument {flag}: {err}")
    return path


def output_dir(prog: str, flag: str, path) -> Path:
    """Create the output folder `path` given by `flag` and prove it writable, before any work; otherwise one line
    naming the flag (an empty path, a file, a path under a file, a read-only or full location) and exit 2."""
    return _checked(prog, flag, path, files.ensure_dir)


def output_file(prog: str, flag: str, path) -> Path:
    """As `output_dir` for an output file: its folder is created and proven writable; `path` must not be a folder."""
    return _checked(prog, flag, path, files.ensure_file_parent)


@contextlib.contextmanager
def writing(prog: str, flag: str, where=None):
    """Run the writes of `flag`'s outputs (in `where`): an OSError becomes one line naming the flag and the file
    (else `where`), with exit code 1 for a disk that filled up during the run (ENOSPC, EDQUOT) and 2 otherwise;
    never a traceback."""
    try:
        yield
    except OSError as err:
        name = err.filename or where
        print(f"{prog}: error: argument {flag}: cannot write{f' {name}' if name else ''}: {err.strerror or err}",
              file=sys.stderr)
        raise SystemExit(1 if err.errno in (errno.ENOSPC, errno.EDQUOT) else 2) from None


# --- devices ------------------------------------------------------------------------------------------------------

MAX_DEVICES = 4096

def add_devices_flag(parser: argparse.ArgumentParser, default: int | None = None,
                     what: str = "the rollout count") -> None:
    """Add `--devices K`: split the rollout batch over K devices (on a CPU, K devices of the host, one per core).

    `default` None: the host's cores (`sharding.host_cores()`, at most the visible accelerators), reduced to the
    largest number of devices that divides `what` (see `split_devices`)."""
    shown = f"the host's {_host_cores()} cores, or the largest divisor of {what} below that" if default is None \
        else str(default)
    parser.add_argument("--devices", type=bounded(int, 1, MAX_DEVICES), default=default, metavar="K",
                        help=f"split the rollouts over K devices (1 to 4096; on a CPU the host is split into K "
                             f"devices, so K = the number of cores uses them all; results equal one device's to "
                             f"float rounding; an explicit K must divide {what}) [default: {shown}]")


def _host_cores() -> int:
    from auvjax.sharding import host_cores

    return host_cores()


def _allowed(values: list[int]) -> str:
    return ", ".join(map(str, values)) if len(values) <= 12 else \
        ", ".join(map(str, values[:10])) + f", ..., {values[-1]}"


def split_devices(prog: str, requested: int | None, counts: dict[str, int | Iterable[int]] | None = None,
                  adapt: bool = True) -> int:
    """The number of devices K to split rollouts over; call before any JAX operation (on a CPU it splits the host).

    `counts` maps a flag (as the error should name it) to the rollout count(s) that K must divide. An explicit
    `requested` K that does not divide every count, or exceeds the visible devices, ends in one line naming
    --devices, the counts and the allowed values, and exit 2. `requested` None (the default): the host's cores,
    at most the visible devices, and with `adapt` the largest number below that which divides every count (1
    when nothing larger does). When JAX has already started (a notebook, a test) the devices it has are used.
    """
    from auvjax import sharding
    import jax

    sizes = sorted({int(n) for v in (counts or {}).values() for n in ([v] if isinstance(v, int) else v)})
    divides = lambda k: all(n % k == 0 for n in sizes)
    if requested is not None and not divides(requested):  # a usage error: before JAX starts
        what = "; ".join(f"{flag} ({', '.join(map(str, [v] if isinstance(v, int) else v))})"
                         for flag, v in counts.items())
        allowed = [k for k in range(1, MAX_DEVICES + 1) if divides(k)]
        fail(prog, f"argument --devices: must divide {what}; allowed: {_allowed(allowed)}; got {requested}")
    want = requested or sharding.host_cores()
    if want > 1:
        try:
            sharding.use_cpu_devices(want)
        except RuntimeError:
            pass  # JAX already started: only the devices it has
    visible = len(jax.devices())
    if requested is None:
        return max(k for k in range(1, min(want, visible) + 1) if divides(k) or not adapt)
    if requested > visible:
        fail(prog, f"argument --devices: must be between 1 and {visible} (the visible {jax.default_backend()} "
                   f"devices), got {requested}")
    return requested


def devices_mesh(prog: str, requested: int | None, num_rollouts: int, flag: str = "--num-rollouts"):
    """The batch mesh for `--devices` and `num_rollouts` rollouts (None for one device); before any JAX operation.
    See `split_devices`: by default the host's cores, reduced to the largest count that divides `num_rollouts`."""
    from auvjax import sharding

    count = split_devices(prog, requested, {flag: num_rollouts})
    return None if count == 1 else sharding.batch_mesh(count)


# --- the persistent compilation cache -------------------------------------------------------------------------------

COMPILE_CACHE_ENV = "AUVJAX_COMPILE_CACHE"
COMPILE_CACHE_OFF = ("", "0", "off")  # values of the flag or the variable that turn the cache off (any case)


def user_cache_dir() -> Path:
    """The default compilation cache: $XDG_CACHE_HOME/auvjax/jax (when absolute), else ~/.cache/auvjax/jax."""
    base = os.environ.get("XDG_CACHE_HOME", "")
    return (Path(base) if os.path.isabs(base) else Path.home() / ".cache") / "auvjax" / "jax"


def compile_cache_dir(value: str | None = None) -> tuple[Path | None, str]:
    """(the cache folder, None for off; what chose it). First `value` (the --compile-cache flag), then
    $AUVJAX_COMPILE_CACHE, then JAX's own $JAX_COMPILATION_CACHE_DIR, then `user_cache_dir()`."""
    for text, source in ((value, "argument --compile-cache"),
                         (os.environ.get(COMPILE_CACHE_ENV), f"environment variable {COMPILE_CACHE_ENV}"),
                         (os.environ.get("JAX_COMPILATION_CACHE_DIR"), "environment variable JAX_COMPILATION_CACHE_DIR")):
        if text is not None:
            return (None if text.strip().lower() in COMPILE_CACHE_OFF else Path(text).expanduser()), source
    return user_cache_dir(), "default"


def add_compile_cache_flag(parser: argparse.ArgumentParser) -> None:
    """Add `--compile-cache DIR|off` (read by `use_compile_cache`)."""
    parser.add_argument("--compile-cache", default=None, metavar="DIR|off",
                        help="persistent XLA compilation cache: compile each program once per machine; 'off' (or 0, "
                             f"or empty) disables it [default: ${COMPILE_CACHE_ENV} (the same values), else "
                             "$JAX_COMPILATION_CACHE_DIR, else $XDG_CACHE_HOME/auvjax/jax or ~/.cache/auvjax/jax]")


def use_compile_cache(value: str | None = None, prog: str | None = None) -> Path | None:
    """Turn JAX's persistent compilation cache on in the folder `compile_cache_dir(value)` (or off); returns it.

    Call it before the first compile (a CLI right after parsing, a notebook in its first cell). Every program is
    cached, whatever its compile time or size (jax_persistent_cache_min_compile_time_secs = 0,
    jax_persistent_cache_min_entry_size_bytes = 0), so a training chunk compiled once loads in a later process.
    A folder that cannot be written is one line naming its source (with `prog`: `fail`, exit 2; else UsageError),
    except the default folder, which only turns the cache off with a note on stderr.
    """
    import jax

    folder, source = compile_cache_dir(value)
    if folder is not None:
        try:
            folder = files.ensure_dir(folder.absolute())
        except files.OutputError as err:
            if source != "default":
                if prog is not None:
                    fail(prog, f"{source}: {err}")
                raise UsageError(f"{source}: {err}") from None
            print(f"{prog or 'auvjax'}: note: compilation cache off: {err}", file=sys.stderr)
            folder = None
    if folder is None:
        jax.config.update("jax_enable_compilation_cache", False)
        jax.config.update("jax_compilation_cache_dir", None)
        return None
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
