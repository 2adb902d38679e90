"""What every `python -m auvjax.<tool>` does before JAX is imported: check JAX's environment variables (one line
naming the variable, exit 2) and turn SIGINT and SIGTERM into `Stopped` (exit 130 / 143, `finally` blocks run)."""
from __future__ import annotations

import atexit
import contextlib
import os
import signal
import sys

# The values JAX's own parser takes (jax._src.config.bool_env), and the platform names JAX knows without plugins.
TRUTH = ("y", "yes", "t", "true", "on", "1", "n", "no", "f", "false", "off", "0")
PLATFORMS = ("cpu", "gpu", "cuda", "rocm", "tpu", "oneapi", "metal")


class Stopped(SystemExit):
    """SIGINT or SIGTERM arrived; raised in the main thread, so writes in progress finish or roll back. Its exit
    code is the shell's 128 + the signal's number (130 for SIGINT, 143 for SIGTERM); uncaught, it prints nothing."""

    def __init__(self, signum: int):
        super().__init__(128 + signum)
        self.signal = signal.Signals(signum).name


def environment_error(environ=os.environ) -> str | None:
    """The one-line complaint about JAX_ENABLE_X64 or JAX_PLATFORMS that JAX would raise as a traceback, or None."""
    x64 = environ.get("JAX_ENABLE_X64")
    if x64 is not None and x64.lower() not in TRUTH:
        return f"environment variable JAX_ENABLE_X64: expected true or false (or 1/0, yes/no, on/off), got {x64!r}"
    platforms = environ.get("JAX_PLATFORMS", "")
    if platforms.strip() and any(p.strip().lower() not in PLATFORMS for p in platforms.split(",")):
        return (f"environment variable JAX_PLATFORMS: expected a comma-separated list of {', '.join(PLATFORMS)} "
                f"(or empty: JAX chooses), got {platforms!r}")
    return None


_stops: list[int] = []  # the signals received, first first
_said: list[bool] = []  # whether the program has said how it stopped (else `_last_word` says it)
_held: list[bool] = []  # inside `stops_held`: a signal is recorded, raised when the block ends


def _stop(signum, frame):
    _stops.append(signum)
    if not _held:
        raise Stopped(signum)


@contextlib.contextmanager
def stops_held():
    """Run the block with SIGINT and SIGTERM recorded but not raised, and raise `Stopped` when it ends if one came:
    for a call that a raise must not cut in two, such as a thread's start (cut inside, the thread may run untracked
    and can no longer be joined)."""
    _held.append(True)
    try:
        yield
    finally:
        _held.pop()
    check_stop()


def check_stop() -> None:
    """Raise `Stopped` if a signal has arrived: its first raise may have been swallowed (Python ignores exceptions
    raised in `__del__` methods and some callbacks), so call this at the safe points of a long loop."""
    if _stops:
        raise Stopped(_stops[0])


def said_how_it_stopped() -> None:
    """The program has printed its own last line about the stop (so the generic one is left out)."""
    _said.append(True)


def _quiet_unraisable(unraisable) -> None:
    """A `Stopped` raised where Python cannot propagate it (a `__del__`, a callback) is left to `check_stop`."""
    if not isinstance(unraisable.exc_value, Stopped):
        sys.__unraisablehook__(unraisable)


def _last_word(prog: str) -> None:
    if _stops and not _said:
        print(f"{prog}: stopped by {signal.Signals(_stops[0]).name}", file=sys.stderr)


def catch_signals(prog: str) -> None:
    """From now on SIGINT and SIGTERM raise `Stopped` in the main thread; a program stopped so that has not said
    so itself ends with the line '<prog>: stopped by SIGINT' (or SIGTERM)."""
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, _stop)
    sys.unraisablehook = _quiet_unraisable
    atexit.register(_last_word, prog)


def prepare_cli() -> None:
    """For a command line (`python -m auvjax.<tool>`): a bad JAX environment variable is one line and exit 2;
    SIGINT and SIGTERM raise `Stopped`. Called by the package's `__init__` before any module imports JAX."""
    tool = sys.orig_argv[sys.orig_argv.index("-m") + 1] if "-m" in sys.orig_argv[:-1] else "auvjax"
    err = environment_error()
    if err is not None:
        print(f"python -m {tool}: error: {err}", file=sys.stderr)
        raise SystemExit(2)
    catch_signals(f"python -m {tool}")
