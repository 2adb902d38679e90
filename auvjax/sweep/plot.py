"""reduction.png: the remaining error ratio LRL/L of every member against each swept hyperparameter, per axis."""
from __future__ import annotations

import numpy as np

from auvjax import report
from auvjax.metrics import AXES
from auvjax.sweep.spec import format_value, varying_component


def _positions(values: list) -> tuple[np.ndarray, list[str] | None, str]:
    """x positions of `values` (numbers, tuples by their first varying component, else categories in order of
    appearance) with the category labels (None for numbers) and a label suffix for tuples."""
    numbers = varying_component(values)
    if numbers is not None:
        return np.asarray(numbers[0], float), None, "" if numbers[1] is None else f"[{numbers[1]}]"
    labels = [format_value(v) for v in values]
    cats = list(dict.fromkeys(labels))
    return np.asarray([cats.index(t) for t in labels], float), cats, ""


def plot_ratio(rows: list[dict], names: list[str], log_names: set[str], best_setting: int, select: str) -> bytes:
    """PNG bytes: one row of panels per swept name (x: its value; log for `log_names`), one column per axis x, y,
    psi (y: the paired median MSE ratio LRL/L on a log axis, whole horizon or steady window as `select`); every
    member a dot (the seeds' spread), each setting's median over its seeds a bar, the best setting in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kind = "median" if select == "mse" else "median_steady"
    names = names or ["setting"]
    fig, axes = plt.subplots(len(names), len(AXES), figsize=(4.2 * len(AXES), 3.3 * len(names)), squeeze=False)
    settings = sorted({r["setting"] for r in rows})
    for i, name in enumerate(names):
        x, cats, suffix = _positions([r[name] for r in rows])
        for j, a in enumerate(AXES):
            ax = axes[i][j]
            ratio = np.asarray([np.nan if r[f"red_{kind}_{a}"] is None else 1.0 - r[f"red_{kind}_{a}"] for r in rows])
            ratio[~(ratio > 0)] = np.nan  # a log axis: undefined or non-positive ratios are not drawn
            for s in settings:
                mine = np.asarray([r["setting"] == s for r in rows])
                label = "best setting" if s == best_setting else "other settings"
                colour = "tab:red" if s == best_setting else "tab:blue"
                first = i == j == 0 and f"{label}: seeds" not in ax.get_legend_handles_labels()[1]
                ax.scatter(x[mine], ratio[mine], s=14, color=colour, alpha=0.55, zorder=3,
                           label=f"{label}: seeds" if first else None)
                if np.isfinite(ratio[mine]).any():
                    ax.scatter(x[mine][:1], [np.nanmedian(ratio[mine])], marker="_", s=300, linewidths=2.5,
                               color=colour, zorder=4, label=f"{label}: median" if first else None)
            ax.axhline(1.0, color="k", lw=0.6)
            if np.isfinite(ratio).any():
                ax.set_yscale("log")
            if cats is not None:
                ax.set_xticks(range(len(cats)), cats, rotation=30)
            elif name in log_names and np.all(x > 0):
                ax.set_xscale("log")
            ax.set_xlabel(name + suffix)
            ax.set_title(f"{a}: LRL/L", fontsize=9)
            ax.grid(alpha=0.3, which="both")
        axes[i][0].set_ylabel("remaining MSE ratio LRL/L")
    axes[0][0].legend(fontsize=7)
    window = "whole horizon" if select == "mse" else "steady window"
    fig.suptitle(f"validation: paired median MSE ratio LRL/L per scenario ({window}); dots: seeds; below 1: "
                 "LRL better", fontsize=10)
    fig.tight_layout()
    data = report.png(fig, dpi=110)
    plt.close(fig)
    return data
