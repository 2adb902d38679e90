"""TensorBoard logs of training (the optional extra `tensorboard`, tensorboardX): each chunk's metrics as scalars,
beside metrics.jsonl (or a sweep's curves.jsonl), which stays the record.

`Boards(DIR)` writes one TensorBoard run per name: `python -m auvjax.train --tensorboard DIR` the run itself in
DIR, `python -m auvjax.sweep --tensorboard DIR` one run per member in DIR/member-NNNN. Every numeric field of a chunk's
row becomes the scalar train/<field> at its vector_steps; `train/updates_per_s` is the chunk's TD3 updates over its
wall seconds, from a run's second chunk on (the first one's wall time holds the compilation).
"""
from __future__ import annotations

from pathlib import Path

from auvjax import cli

AXIS = ("chunk", "vector_steps", "member", "program", "wall_s")  # a row's position, not a scalar to plot
EXTRA = "tensorboard"


def check(prog: str, flag: str, logdir) -> Path | None:
    """`logdir` (None: no logs) created and writable and tensorboardX importable; else one line naming `flag`, exit
    2."""
    if logdir is None:
        return None
    try:
        import tensorboardX  # noqa: F401
    except ImportError as err:
        cli.fail(prog, f"argument {flag}: needs the optional extra {EXTRA} (pip install -e \".[{EXTRA}]\"): {err}")
    return cli.output_dir(prog, flag, logdir)


class Boards:
    """tensorboardX writers under one folder, one per run name ("" is the folder itself), opened on first use;
    with no folder (None) writing does nothing."""

    def __init__(self, logdir=None):
        self.logdir, self._writers, self._wall = None if logdir is None else Path(logdir), {}, {}

    def write(self, row: dict, name: str = "") -> None:
        """Add the chunk `row` (a metrics.jsonl or curves.jsonl line) to run `name` and flush it to disk."""
        if self.logdir is None:
            return
        from tensorboardX import SummaryWriter

        if name not in self._writers:
            self._writers[name] = SummaryWriter(str(self.logdir / name) if name else str(self.logdir))
        writer, step = self._writers[name], int(row["vector_steps"])
        for key, value in row.items():
            if key not in AXIS and isinstance(value, (int, float)) and not isinstance(value, bool):
                writer.add_scalar(f"train/{key}", value, step)
        last, self._wall[name] = self._wall.get(name), row["wall_s"]
        if last is not None and row["wall_s"] > last:
            writer.add_scalar("train/updates_per_s", row["updates"] / (row["wall_s"] - last), step)
        writer.flush()

    def close(self) -> None:
        """Close every writer."""
        for writer in self._writers.values():
            writer.close()
        self._writers = {}
