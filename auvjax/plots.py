"""Figures: XY track and components against the reference, tracking errors, forces.

Each function builds a `matplotlib.figure.Figure` without pyplot (so it neither changes the backend nor
interferes with inline notebook figures), saves it when given a path, and returns it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from auvjax import report

LABELS = ("x [m]", "y [m]", "psi [rad]")


def _first(trace, name, i=0):
    return np.asarray(getattr(trace, name))[..., i]


def plot_trajectory(trace, path: Path | None = None, title: str = "", others: dict | None = None) -> Figure:
    """XY track against the reference and x, y, psi against time, for rollout 0 of one or more traces."""
    traces = {"": trace} if others is None else others
    fig = Figure(figsize=(12, 6))
    ax_xy = fig.add_subplot(1, 2, 1)
    axes = [fig.add_subplot(3, 2, 2 * i + 2) for i in range(3)]
    first = next(iter(traces.values()))
    t, eta_d = _first(first, "t"), _first(first, "eta_d")
    ax_xy.plot(eta_d[:, 0], eta_d[:, 1], "k--", label="reference")
    for label, tr in traces.items():
        eta = _first(tr, "eta")
        ax_xy.plot(eta[:, 0], eta[:, 1], label=label or "vehicle")
        for i, ax in enumerate(axes):
            ax.plot(t, eta[:, i], label=label or "vehicle")
    for i, ax in enumerate(axes):
        ax.plot(t, eta_d[:, i], "k--", label="reference")
        ax.set_ylabel(LABELS[i])
    axes[-1].set_xlabel("t [s]")
    ax_xy.set_xlabel("x [m]")
    ax_xy.set_ylabel("y [m]")
    ax_xy.set_aspect("equal", "datalim")
    ax_xy.legend(loc="best")
    return _save(fig, path, title)


def plot_errors(traces: dict, path: Path | None = None, title: str = "") -> Figure:
    """Tracking errors e_x, e_y, e_psi against time for rollout 0 of each trace."""
    fig = Figure(figsize=(9, 7))
    axes = fig.subplots(3, 1, sharex=True)
    for label, tr in traces.items():
        t, e = _first(tr, "t"), _first(tr, "e")
        for i, ax in enumerate(axes):
            ax.plot(t, e[:, i], label=label)
    return _finish_stack(fig, axes, ["e_" + label for label in LABELS], path, title)


def plot_forces(trace, path: Path | None = None, tau_max=None, title: str = "") -> Figure:
    """Nominal, compensating and total (applied) forces against time for rollout 0, with limits if finite."""
    fig = Figure(figsize=(9, 7))
    axes = fig.subplots(3, 1, sharex=True)
    t = _first(trace, "t")
    for i, ax in enumerate(axes):
        ax.plot(t, _first(trace, "tau_nominal")[:, i], label="nominal")
        ax.plot(t, _first(trace, "tau_extra")[:, i], label="compensating")
        ax.plot(t, _first(trace, "tau")[:, i], "k", lw=0.8, label="total")
        if tau_max is not None and np.isfinite(tau_max[i]):
            for sgn in (-1, 1):
                ax.axhline(sgn * tau_max[i], color="r", ls=":", lw=1)
    return _finish_stack(fig, axes, ("X [N]", "Y [N]", "N [N m]"), path, title)


def _finish_stack(fig, axes, ylabels, path, title: str) -> Figure:
    for ax, label in zip(axes, ylabels):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best")
    axes[-1].set_xlabel("t [s]")
    return _save(fig, path, title)


def _save(fig: Figure, path, title: str) -> Figure:
    fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        report.write_figure(path, fig, dpi=110)
    return fig
