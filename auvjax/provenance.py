"""Where a result came from: the git commit (and whether the tree had uncommitted changes), the machine, the versions.

`record()` is what every results file carries under its `"provenance"` key (written by `auvjax.report.write`: every
study's JSON, the CLIs' eval.json, metrics.json and sweep.json, `auvjax.bench`'s reports) and what a Markdown
report's provenance line is made from. Git is asked with a short timeout; without git, or outside a repository, the commit
and dirty fields are null and nothing fails. "Dirty" counts changes to tracked files outside `experiments/results/`: a
run's own new outputs are untracked, and a study that rewrites its committed results (one after another) would
otherwise call the code dirty.
"""
from __future__ import annotations

import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path

PACKAGES = ("jax", "jaxlib", "flax", "optax", "numpy")
GIT_TIMEOUT_S = 5.0
RESULTS = "experiments/results"  # committed outputs: changes there do not make the code dirty


def cpu_model() -> str | None:
    """The CPU's model name (from /proc/cpuinfo on Linux, else `platform.processor()`; None when unknown)."""
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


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
    return {"commit": sha.strip() if sha else None, "dirty": None if status is None else bool(status.strip()),
            "machine": {"cpu": cpu_model(), "cores": os.cpu_count(), "platform": platform.platform()},
            "versions": {"python": platform.python_version(), **{p: _version(p) for p in PACKAGES}}}

