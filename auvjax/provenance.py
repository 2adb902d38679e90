"""Where a result came from: the git commit (and whether the tree had uncommitted changes), the machine, the versions.

`record()` is what every results file carries under its `"provenance"` key (written by `auvjax.report.write`: every
study's JSON, the CLIs' eval.json, metrics.json and sweep.json, `auvjax.bench`'s reports) and what a Markdown
report's provenance line is made from. Git is asked with a short timeout; without git, or outside a repository, the commit
and dirty fields are null and nothing fails. "Dirty" counts changes to tracked files outside `experiments/results/`: a
run's own new outputs are untracked, and a study that rewrites its committed results (one after another) would
otherwise call the code dirty.

`backfill(path)` gives a results JSON written before `record()` existed a block marked `"backfilled"`: the last
commit that changed the file, dirty unknown, the machine and versions only as far as the file itself records them
(its `environment`, `versions` or `cpu` fields); every other byte of the file stays as it was.
"""
from __future__ import annotations

import json
import os
import platform
import re
import subprocess
from importlib import metadata
from pathlib import Path

from auvjax import files

PACKAGES = ("jax", "jaxlib", "flax", "optax", "numpy")
GIT_TIMEOUT_S = 5.0
RESULTS = "experiments/results"  # committed outputs: changes there do not make the code dirty
KEY = "provenance"  # the results files' top-level key
BACKFILLED = ("added after the fact from git history: commit is the last one that changed this file (it may only have "
              "compacted or trimmed it); the run's own commit, whether its tree was dirty and its platform were not "
              "recorded")
STYLES = ({"separators": (",", ":")}, {}, {"indent": 2})  # the layouts a results JSON is found in (compact first)


def _cpuinfo() -> str:
    """The text of /proc/cpuinfo ('' where there is none: not Linux)."""
    try:
        with open("/proc/cpuinfo") as info:
            return info.read()
    except OSError:
        return ""


def _field(cpuinfo: str, name: str) -> str | None:
    """The value of the first `name : value` line of `cpuinfo` (None when there is none)."""
    line = next((ln for ln in cpuinfo.splitlines() if ln.startswith(name)), None)
    return None if line is None else line.split(":", 1)[1].strip()


def cpu_model(cpuinfo: str | None = None) -> str | None:
    """The CPU's model name (from `cpuinfo`, the text of /proc/cpuinfo, read when not given; else
    `platform.processor()`; None when unknown)."""
    return _field(_cpuinfo() if cpuinfo is None else cpuinfo, "model name") or platform.processor() or None


# XLA:CPU compiles for the widest vector extension the CPU has, and the float bits of a training run change with it
# (the tiny preset's trained actor differs under --xla_cpu_max_isa=AVX2 on an AVX-512 CPU): widest first.
ISAS = (("avx512f", "AVX512"), ("avx2", "AVX2"), ("avx", "AVX"), ("sse4_2", "SSE4_2"))


def vector_isa(cpuinfo: str | None = None) -> str | None:
    """The widest x86 vector extension in the CPU's flags (`cpuinfo`: the text of /proc/cpuinfo, read when not
    given), in the spelling `--xla_cpu_max_isa` takes; None when unknown (no /proc/cpuinfo, another architecture)."""
    flags = set((_field(_cpuinfo() if cpuinfo is None else cpuinfo, "flags") or "").split())
    return next((name for flag, name in ISAS if flag in flags), None)


def _git(root: Path, *args: str) -> str | None:
    """stdout of `git -C root ARGS`, or None when git is missing, fails or times out."""
    try:
        proc = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=GIT_TIMEOUT_S)
    except (OSError, subprocess.SubprocessError):
        return None
    return proc.stdout if proc.returncode == 0 else None


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def record(root: Path | str | None = None) -> dict:
    """The commit, dirty flag, machine and versions of this run; `root` is the repository (default: the package's)."""
    root = Path(__file__).resolve().parent if root is None else Path(root)
    sha = _git(root, "rev-parse", "HEAD")
    status = None if sha is None else _git(root, "status", "--porcelain", "--untracked-files=no", "--",
                                           f":(top,exclude){RESULTS}")
    info = _cpuinfo()
    return {"commit": sha.strip() if sha else None, "dirty": None if status is None else bool(status.strip()),
            "machine": {"cpu": cpu_model(info), "isa": vector_isa(info), "cores": os.cpu_count(),
                        "platform": platform.platform()},
            "versions": {"python": platform.python_version(), **{p: _version(p) for p in PACKAGES}}}



def backfilled(result: dict, commit: str | None) -> dict:
    """A record-shaped block for `result` written before `record()`: `commit` given, dirty and platform unknown, the
    machine and versions only where `result` records them (None elsewhere), marked `"backfilled"`."""
    env, versions = result.get("environment") or {}, result.get("versions") or {}
    cpu, cores = env.get("cpu_model"), env.get("cpu_count")
    stated = re.fullmatch(r"(.+), (\d+) cores", str(result.get("cpu", "")))  # "AMD EPYC, 2 cores"
    if cpu is None and stated:
        cpu, cores = stated[1], int(stated[2])
    return {"commit": commit, "dirty": None, "machine": {"cpu": cpu, "cores": cores, "platform": None},
            "versions": {"python": env.get("python"), **{p: versions.get(p, env.get(p)) for p in PACKAGES}},
            "backfilled": BACKFILLED}


def backfill(path: Path | str) -> dict | None:
    """Append a `backfilled` block to the results JSON at `path` (atomically, in the file's own layout, every other byte
    kept); None, and nothing written, when it already has a provenance block."""
    path = Path(path).resolve()
    text = path.read_text()
    result = files.read_json(path)
    if KEY in result:
        return None
    style = next((s for s in STYLES if json.dumps(result, allow_nan=False, **s) + "\n" == text), None)
    if style is None:
        raise ValueError(f"{path}: not in a layout this writer reproduces byte for byte ({len(STYLES)} tried)")
    commit = _git(path.parent, "log", "-1", "--format=%H", "--", path.name)
    block = backfilled(result, (commit or "").strip() or None)
    files.write_text(path, json.dumps({**result, KEY: block}, allow_nan=False, **style) + "\n")
    return block
