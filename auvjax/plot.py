"""Learning curves of training runs from their metrics.jsonl: `python -m auvjax.plot RUN [RUN ...] [--out
curves.png]`.

One panel per metric (reward per step, tracking MSE in x, y and psi, critic loss, mean Q, diverged rollouts per
chunk), against vector steps, one line per run (labelled by its folder); MSE and critic loss on log axes. A RUN is
a run folder of `python -m auvjax.train` or its metrics.jsonl.
"""
from __future__ import annotations

import sys
from pathlib import Path

from auvjax import cli, files, report

PROG = "python -m auvjax.plot"
PANELS = (("reward", "reward per step", False), ("mse_x", "MSE x [m^2]", True), ("mse_y", "MSE y [m^2]", True),
          ("mse_psi", "MSE psi [rad^2]", True), ("critic_loss", "critic loss", True), ("q_mean", "mean Q", False),
          ("diverged", "diverged rollouts", False))
METRICS = "metrics.jsonl"


def read_curves(run) -> list[dict]:
    """The chunk rows of a run folder's (or a metrics.jsonl file's) log; FileFormatError (one line) when it is
    missing, empty or lacks a panel's field."""
    path = Path(run)
    path = path / METRICS if path.is_dir() else path
    if not path.is_file():
        raise files.FileFormatError(f"{path} does not exist (expected a run folder or its {METRICS})")
    rows = files.read_jsonl(path)
    if not rows:
        raise files.FileFormatError(f"{path} holds no chunk yet")
    for i, row in enumerate(rows):
        missing = [k for k, _, _ in PANELS if not isinstance(row, dict) or not isinstance(row.get(k), (int, float))]
        if missing or not isinstance(row.get("vector_steps"), int):
            field = (missing or ["vector_steps"])[0]
            raise files.FileFormatError(f"{path} line {i + 1} is not a metrics row (no number {field})")
    return rows


def plot_curves(curves: dict[str, list[dict]], path=None):
    """The learning-curve figure of {label: rows}, written to `path` (PNG, atomically) when given."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 6.5))
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 4).ravel()
    for ax, (key, label, log) in zip(axes, PANELS):
        for name, rows in curves.items():
            ax.plot([r["vector_steps"] for r in rows], [r[key] for r in rows], marker=".", label=name)
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("vector steps")
        if log and all(r[key] > 0 for rows in curves.values() for r in rows):
            ax.set_yscale("log")
    axes[-1].axis("off")
    axes[-1].legend(*axes[0].get_legend_handles_labels(), loc="center", fontsize=8)
    fig.tight_layout()
    if path is not None:
        report.write_figure(path, fig, dpi=100)
    return fig


def main(argv=None) -> int:
    """CLI entry point."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", metavar="RUN", help="run folders (or their metrics.jsonl)")
    p.add_argument("--out", default="curves.png", metavar="FILE", help="the PNG to write [default: curves.png]")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    curves = {}
    for run in args.runs:
        try:
            rows = read_curves(run)
        except files.FileFormatError as err:
            cli.fail(PROG, f"argument RUN: {err}")
        label = Path(run).name if Path(run).is_dir() else Path(run).parent.name
        curves[label if label not in curves else str(run)] = rows
    out = cli.output_file(PROG, "--out", args.out)
    with cli.writing(PROG, "--out", out):
        plot_curves(curves, out)
    print(f"wrote {out}: {len(curves)} run(s), {sum(map(len, curves.values()))} chunks")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
