"""What a benchmark report records about the machine it ran on, and how a report is written (strict JSON with its
provenance, through `auvjax.report.write`)."""

from __future__ import annotations

import os
import platform
from pathlib import Path

import jax
import numpy as np

from auvjax import files
from auvjax import report as reports
from auvjax.provenance import cpu_model


def load_average() -> float | None:
    """The 1-minute load average (other work on the machine skews every timing)."""
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else None


def environment(load_at_start: float | None = None) -> dict:
    """What the numbers were measured on."""
    dev = jax.devices()[0]
    return {"backend": jax.default_backend(), "device": str(getattr(dev, "device_kind", dev)),
            "cpu_model": cpu_model(), "cpu_count": os.cpu_count(), "machine": platform.machine(),
            "python": platform.python_version(),
            "jax": jax.__version__, "numpy": np.__version__,
            "load_avg_1min_start": load_at_start, "load_avg_1min_end": load_average()}


def write_json(path, obj: dict) -> Path:
    """Write `obj` with its provenance as strict JSON (non-finite numbers as null) to `path` atomically, creating its
    folder (`auvjax.report.write`); returns the path."""
    path = files.ensure_file_parent(path)
    reports.write(path, obj)
    return path
