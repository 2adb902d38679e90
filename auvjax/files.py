"""Files a run depends on: atomic writes, strict JSON, a run-folder lock and output checks made before any work.

Every JSON the project writes goes through `write_json`/`append_jsonl` (non-finite floats become null, so any
strict parser reads it) and every JSON it reads goes through `read_json` (NaN and Infinity rejected, a broken
file is one `FileFormatError` line). Writes go to a temporary file in the same folder that is flushed, fsynced and
renamed over the target, so a crash leaves either the old file or the new one, never half of one.
"""
from __future__ import annotations

import errno
import fcntl
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

LOCK = ".lock"


class FileFormatError(ValueError):
    """A file the project reads is missing, truncated, corrupt or not what it should be; the message says which."""


class OutputError(OSError):
    """An output location that cannot be written; the message names it and why."""


EXACT = frozenset({"config", "settings", "grid", "grids"})  # keys that hold a run's inputs: never rounded
MEASURED = frozenset({"validation", "test"})  # under an EXACT key, a setting's measured results: rounded after all


def finite_json(obj: Any, digits: int | None = None, held: int | None = None) -> Any:
    """`obj` with every non-finite float replaced by None and tuples by lists (numpy scalars become Python ones);
    with `digits`, every finite float rounded to that many significant digits, except under an `EXACT` key (where
    `held` keeps the digits for a `MEASURED` key below it)."""
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if k in EXACT and digits is not None:
                out[str(k)] = finite_json(v, None, digits)
            elif k in MEASURED and held is not None:
                out[str(k)] = finite_json(v, held)
            else:
                out[str(k)] = finite_json(v, digits, held)
        return out
    if isinstance(obj, (list, tuple)):
        return [finite_json(v, digits, held) for v in obj]
    if hasattr(obj, "item") and getattr(obj, "ndim", 1) == 0:
        obj = obj.item()
    if isinstance(obj, float):
        if not math.isfinite(obj):
            return None
        if digits is not None:
            return float(f"{obj:.{digits}g}")
    return obj


def dumps(obj: Any, indent: int | None = 2) -> str:
    """Strict JSON text of `obj` (non-finite floats as null)."""
    return json.dumps(finite_json(obj), indent=indent, allow_nan=False)


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bytes(path: Path | str, data: bytes) -> Path:
    """Write `data` to `path` atomically (temporary file in the same folder, flush, fsync, rename)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # the permissions of an ordinary new file, not mkstemp's 0600
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return path


def write_text(path: Path | str, text: str) -> Path:
    """Write `text` (UTF-8) to `path` atomically."""
    return write_bytes(path, text.encode("utf-8"))


def write_json(path: Path | str, obj: Any, indent: int | None = 2) -> Path:
    """Write `obj` as strict JSON to `path` atomically."""
    return write_text(path, dumps(obj, indent) + "\n")


def write_compact_json(path: Path | str, obj: Any, digits: int) -> Path:
    """Write `obj` as strict JSON to `path` atomically, without whitespace and with every float to `digits`
    significant digits."""
    text = json.dumps(finite_json(obj, digits), separators=(",", ":"), allow_nan=False)
    return write_text(path, text + "\n")


def _reject_constant(name: str):
    raise ValueError(f"non-finite number {name} is not strict JSON")


def _unique_keys(pairs):
    seen = {}
    for k, v in pairs:
        if k in seen:
            raise ValueError(f"duplicate key {k!r}")
        seen[k] = v
    return seen


def _depth(obj) -> int:
    """How deeply lists and objects nest in `obj` (0 for a number or a string), without recursion."""
    deepest, todo = 0, [(obj, 1)]
    while todo:
        node, level = todo.pop()
        if isinstance(node, (dict, list)):
            deepest = max(deepest, level)
            todo.extend((v, level + 1) for v in (node.values() if isinstance(node, dict) else node))
    return deepest


def loads(text: str, what: str = "JSON", unique_keys: bool = False, max_depth: int | None = None) -> Any:
    """Parse strict JSON (NaN and Infinity rejected; with `unique_keys` a key given twice in one object, which
    JSON parsers silently resolve last-wins, too; with `max_depth` lists and objects nested deeper); a bad document
    is one `FileFormatError` line."""
    try:
        data = json.loads(text, parse_constant=_reject_constant, object_pairs_hook=_unique_keys if unique_keys else None)
    except ValueError as err:  # JSONDecodeError is a ValueError
        raise FileFormatError(f"{what} is not valid strict JSON: {err}") from None
    except RecursionError:
        raise FileFormatError(f"{what} nests lists or objects too deeply") from None
    if max_depth is not None and _depth(data) > max_depth:
        raise FileFormatError(f"{what} nests lists or objects more than {max_depth} deep")
    return data


def read_json(path: Path | str, max_bytes: int | None = None, **checks) -> Any:
    """Read a strict-JSON file (at most `max_bytes`, when given; `checks` as `loads`); missing, unreadable,
    oversized, non-UTF-8 or malformed files are one `FileFormatError` line."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = f.read() if max_bytes is None else f.read(max_bytes + 1)
        text = data.decode("utf-8")
    except FileNotFoundError:
        raise FileFormatError(f"{path} does not exist") from None
    except UnicodeDecodeError:
        raise FileFormatError(f"{path} is not UTF-8 text") from None
    except OSError as err:
        raise FileFormatError(f"{path} cannot be read: {err.strerror}") from None
    if max_bytes is not None and len(data) > max_bytes:
        raise FileFormatError(f"{path} is larger than {max_bytes} bytes")
    if not text.strip():
        raise FileFormatError(f"{path} is empty")
    return loads(text, str(path), **checks)


def append_jsonl(handle, obj: Any) -> None:
    """Append one strict-JSON line to an open text file and push it to disk."""
    handle.write(dumps(obj, indent=None) + "\n")
    handle.flush()
    os.fsync(handle.fileno())


def read_jsonl(path: Path | str) -> list:
    """The objects of a strict JSON-lines file (a torn last line, from a crash mid-write, is dropped)."""
    path = Path(path)
    if not path.exists():
        return []
    lines = path.read_bytes().decode("utf-8", errors="replace").split("\n")
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(loads(line, f"{path} line {i + 1}"))
        except FileFormatError:
            if i == len(lines) - 1:  # no newline yet: the write was torn
                break
            raise
    return rows


def _why(err: OSError) -> str:
    reasons = {errno.EACCES: "permission denied", errno.EROFS: "read-only file system", errno.ENOSPC: "disk full",
               errno.EEXIST: "exists", errno.ENOTDIR: "a path component is a file", errno.EISDIR: "is a folder"}
    return reasons.get(err.errno, err.strerror or str(err))


def _probe(directory: Path) -> None:
    """Create and remove a small file in `directory` to prove it is writable (and not full)."""
    fd, tmp = tempfile.mkstemp(prefix=".probe.", dir=directory)
    try:
        os.write(fd, b"\0" * 4096)
        os.fsync(fd)
    finally:
        os.close(fd)
        os.unlink(tmp)


NAME_MAX, PATH_MAX = 255, 4095  # bytes of one path component and of a whole path (Linux)


def check_length(path: Path | str) -> Path:
    """`path`, unless a component of it is longer than NAME_MAX bytes or the whole longer than PATH_MAX (the
    system calls would fail with 'File name too long'): then `OutputError` naming the component."""
    path = Path(path)
    if len(os.fsencode(path)) > PATH_MAX:
        raise OutputError(f"the path is {len(os.fsencode(path))} bytes long (at most {PATH_MAX})")
    for part in path.parts:
        if len(os.fsencode(part)) > NAME_MAX:
            shown = part if len(part) <= 40 else part[:20] + "..." + part[-12:]
            raise OutputError(f"the path component {shown!r} is {len(os.fsencode(part))} bytes long (at most "
                              f"{NAME_MAX})")
    return path


def ensure_dir(path: Path | str) -> Path:
    """Create folder `path` (and parents) and prove it is writable; `OutputError` naming the reason otherwise."""
    if not str(path).strip():
        raise OutputError("empty path")
    path = check_length(path)
    for parent in (path, *path.parents):
        if parent.exists() and not parent.is_dir():
            raise OutputError(f"{path}: {parent} is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        _probe(path)
    except OSError as err:
        raise OutputError(f"{path} is not writable ({_why(err)})") from None
    return path


def ensure_file_parent(path: Path | str) -> Path:
    """Check that file `path` can be written (its folder is created); `OutputError` naming the reason otherwise."""
    if not str(path).strip():
        raise OutputError("empty path")
    path = check_length(path)
    if path.is_dir():
        raise OutputError(f"{path} is a folder, not a file")
    ensure_dir(path.parent)
    return path


def remove_temporaries(directory: Path | str, names) -> list[Path]:
    """Remove the temporary files (`.NAME.*.tmp`) that atomic writes of the files `names` in `directory` left when
    their process was killed; call it only while holding the folder's `RunLock` (no write of ours is in flight)."""
    removed = []
    for name in names:
        for tmp in Path(directory).glob(f".{name}.*.tmp"):
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


class RunLock:
    """An exclusive, non-blocking lock on a run folder (`.lock`, flock): a second user fails at once with one line.

    The operating system drops the lock when the process dies, so a killed run never leaves a stale lock.
    """

    def __init__(self, directory: Path | str):
        self.path = Path(directory) / LOCK
        self._fd: int | None = None

    def __enter__(self) -> "RunLock":
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except IsADirectoryError:
            raise OutputError(f"{self.path} is a folder, not the lock file (remove it)") from None
        except OSError as err:
            raise OutputError(f"{self.path} cannot be opened ({_why(err)})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputError(f"{self.path.parent} is in use by another process (locked)") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
