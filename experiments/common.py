"""Helpers shared by the experiment scripts: batched evaluation over a grid of cells, aggregation, JSON, tables.

Every grid evaluation is ONE jitted program: `jax.vmap` over cells (a pytree of arrays with a leading axis:
gains, model-error sizes, disturbance amplitudes, actor parameters, keys) of `auvjax.rollout.make_rollout`, its
rollouts split over the devices of a `sharding.batch_mesh` when given one. Only traced config fields may vary
between cells; static ones (controller kind, error mode, reference) need one grid each. Results go through
`auvjax.report.write` (provenance stamped; atomic, strict JSON: non-finite numbers as null).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import cli, report, sharding
from auvjax.checkpoint import CHECKPOINT
from auvjax.metrics import AXES
from auvjax.rollout import make_rollout
from auvjax.scenarios import SCENARIOS
from auvjax.stats import mean_ci
from auvjax.streams import stream_key
from auvjax.trainer import TrainConfig, make_trainer

# The paper's Table 1 (MSE per axis) and the reductions it implies.
PAPER_TABLE1 = {"L": {"x": 0.0053, "y": 0.0049, "psi": 0.0006}, "LRL": {"x": 0.0024, "y": 0.0014, "psi": 0.0002}}
PAPER_REDUCTION = {a: 1.0 - PAPER_TABLE1["LRL"][a] / PAPER_TABLE1["L"][a] for a in AXES}
METRICS = ("mse", "mse_steady")


def grid_rollouts(sim_of: Callable, num_rollouts: int, comp_of: Callable | None = None, action_scale=None,
                  mesh=None):
    """`f(cells, keys) -> (per_rollout, diverged)`, jitted and vmapped over the leading axis of `cells` and `keys`.

    `sim_of(cell) -> SimConfig` and `comp_of(cell) -> compensator or None` build one cell's simulation; per-rollout
    metrics come back with shape (cells, 3, N) per axis field and (cells, N) for scalars. `mesh` (a
    `sharding.batch_mesh` whose size divides N, e.g. `sharding.rollout_mesh`) splits every cell's rollouts over
    its devices, with the results of one device to float rounding.
    """
    def one(cell, key):
        comp = None if comp_of is None else comp_of(cell)
        per, diverged, _ = make_rollout(sim_of(cell), num_rollouts, compensator=comp, action_scale=action_scale,
                                        mesh=mesh)(key)
        return per, diverged

    return jax.jit(jax.vmap(one))



def parse_seeds(p: argparse.ArgumentParser, text: str) -> list[int]:
    """'100-104' or '100,102' -> distinct non-negative seeds, or a one-line usage error."""
    try:
        if "-" in text:
            low, high = (int(v) for v in text.split("-"))
            seeds = list(range(low, high + 1))
        else:
            seeds = [int(v) for v in text.split(",")]
    except ValueError:
        p.error(f"argument --seeds: expected A-B or a comma list of integers, got {text!r}")
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0 or max(seeds) >= 2**31:
        p.error(f"argument --seeds: need distinct seeds between 0 and 2147483647, got {text!r}")
    return seeds


def add_scenario_study_flags(p: argparse.ArgumentParser, seeds: str, tiny_seeds: str, eval_what: str) -> None:
    """--seeds, --eval-rollouts, --tune-rollouts and --scenarios of a study over the scenario presets (baselines.py,
    residual.py); `resolve_scenario_study_flags` fills their defaults and checks them after parsing."""
    p.add_argument("--seeds", default=None, help="fresh seeds, never used while developing: a range A-B or a comma "
                   f"list [{seeds}; --tiny: {tiny_seeds}]")
    p.add_argument("--eval-rollouts", type=cli.bounded(int, 1, 1 << 20), default=None,
                   help=f"{eval_what} rollouts per seed and row (1 to 1048576) [256; --tiny: 4]")
    p.add_argument("--tune-rollouts", type=cli.bounded(int, 1, 1 << 20), default=None,
                   help="validation rollouts per grid cell (1 to 1048576) [256; --tiny: 4]")
    p.add_argument("--scenarios", default="paper,realistic",
                   help=f"comma list of scenarios out of {', '.join(SCENARIOS)} [paper,realistic]")


def resolve_scenario_study_flags(p: argparse.ArgumentParser, args: argparse.Namespace, seeds: str,
                                 tiny_seeds: str) -> None:
    """The seeds parsed, the rollout counts defaulted (by --tiny) and the scenarios checked (one line and exit 2)."""
    args.seeds = parse_seeds(p, args.seeds or (tiny_seeds if args.tiny else seeds))
    args.eval_rollouts = args.eval_rollouts or (4 if args.tiny else 256)
    args.tune_rollouts = args.tune_rollouts or (4 if args.tiny else 256)
    names = args.scenarios.split(",")
    if not names or any(n not in SCENARIOS for n in names) or len(set(names)) != len(names):
        p.error(f"argument --scenarios: expected distinct names out of {', '.join(SCENARIOS)}, got "
                f"{args.scenarios!r}")
    args.scenarios = names


def train_seeds(cfg: TrainConfig, seeds: list[int], devices: int = 1):
    """(state, metrics) of `trainer.train` for every seed (on its train stream), in ONE program: vmapped over the
    seeds and, on `devices` > 1, split over that many devices with `jax.shard_map` (the seeds padded to a multiple
    of the devices with copies of the last one, dropped from the outputs). Leading axis: the seed."""
    from jax.sharding import PartitionSpec

    train = jax.vmap(make_trainer(cfg).train, in_axes=(0, None))
    padded = list(seeds)
    if devices > 1:
        mesh = sharding.population_mesh(jax.devices()[:devices])
        padded = sharding.pad_list(padded, sharding.padded_size(len(seeds), mesh))
        train = jax.shard_map(train, mesh=mesh, in_specs=(sharding.spec(True), PartitionSpec()),
                              out_specs=sharding.spec(True), check_vma=False)
    state, metrics = jax.jit(train)(stack_keys(stream_key(s, "train") for s in padded), cfg)
    return jax.tree.map(lambda x: x[:len(seeds)], (state, metrics))

def split_cells(per, diverged) -> list[tuple[dict, np.ndarray]]:
    """Per-cell (per_rollout, diverged) as NumPy, from a grid result."""
    per, diverged = jax.device_get(per), np.asarray(jax.device_get(diverged))
    return [({k: np.asarray(v)[i] for k, v in per.items()}, diverged[i]) for i in range(diverged.shape[0])]


def stack_keys(keys) -> jax.Array:
    """A batch of typed PRNG keys."""
    return jnp.stack(list(keys))


def across_seeds(per_seed: list[dict]) -> dict:
    """Mean and 95% CI across seeds of the per-seed means (seeds whose rollouts all diverged are left out)."""
    out: dict = {"per_seed": per_seed}
    for name in METRICS + ("rmse", "rmse_steady", "max_err"):
        vals = {a: [s[name][a] for s in per_seed if s[name][a] is not None] for a in AXES}
        stats = {a: mean_ci(np.asarray(vals[a])) for a in AXES}
        out[name] = {a: stats[a][0] for a in AXES}
        out[name + "_ci95"] = {a: stats[a][1] for a in AXES}
    for name in ("energy", "sat_frac"):
        out[name], out[name + "_ci95"] = mean_ci(np.asarray([s[name] for s in per_seed if s[name] is not None]))
    out["diverged"] = int(sum(s["diverged"] for s in per_seed))
    out["num_rollouts"] = int(sum(s["num_rollouts"] for s in per_seed))
    out["diverged_per_seed"] = [int(s["diverged"]) for s in per_seed]
    out["seeds"] = len(per_seed)
    return out


def pool(runs: list[tuple]) -> tuple[dict, np.ndarray]:
    """Concatenate (per_rollout, diverged) of several seeds along the rollout axis (scenarios stay paired)."""
    per = {k: np.concatenate([np.asarray(p[k]) for p, _ in runs], axis=-1) for k in runs[0][0]}
    return per, np.concatenate([np.asarray(d) for _, d in runs])


def fmt(m, c=None, digits: int = 3) -> str:
    """'m ± c' in scientific notation, 'n/a' for None."""
    if m is None:
        return "n/a"
    return f"{m:.{digits}e}" + (f" ± {c:.1e}" if c is not None else "")


def pct(x) -> str:
    """A fraction as a signed percentage, 'n/a' for None."""
    return "n/a" if x is None else f"{100 * x:+.1f} %"


def ratio_str(x) -> str:
    """A ratio with a marker where it is worse than 1."""
    if x is None:
        return "n/a"
    return f"**{x:.3g}**" if x > 1 else f"{x:.3g}"


def check_runs(parser, runs) -> None:
    """One line and exit 2 (through `parser.error`) for a --run folder without a checkpoint."""
    for run in runs:
        if not (Path(run) / CHECKPOINT).exists():
            parser.error(f"argument --run: no {CHECKPOINT} in {run}")


def check_report_args(parser, runs, name: str) -> None:
    """One line and exit 2 (through `parser.error`) for a --run folder without a checkpoint or a --name that is not
    a file name."""
    check_runs(parser, runs)
    if not name.strip() or "/" in name:
        parser.error(f"argument --name: expected a file name, got {name!r}")


def command_line() -> str:
    """How this script was invoked (for the reports)."""
    return " ".join(["python", os.path.relpath(sys.argv[0])] + sys.argv[1:])


def run_study(prog: str, args: argparse.Namespace, name: str, body: Callable[[], dict], markdown) -> tuple[dict, Path]:
    """A study's frame: the compile cache on, --out checked writable before any work, then `body()`'s fields after
    the command line, backend, seeds and streams (chosen on validation, reported on test), with the wall time,
    written to `name`.json and .md in --out; returns the result and the folder."""
    t0 = time.perf_counter()
    cli.use_compile_cache(args.compile_cache, prog)
    out = cli.output_dir(prog, "--out", args.out)
    res = {"command": command_line(), "backend": jax.default_backend(), "seeds": args.seeds,
           "streams": {"select": "validation", "report": "test"}, **body(), "wall_s": time.perf_counter() - t0}
    with cli.writing(prog, "--out", out):
        report.write(out / f"{name}.json", res, markdown, compact=True)
    return res, out


def pareto_figure(res: dict, path: Path, style: Callable[[dict], tuple[dict, str]], title: str) -> None:
    """Median MSE against control rate per axis (columns) and scenario (rows) of `res["scenarios"]`, log-log, one
    point per row; `style(row) -> (scatter keywords, label)`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    names = list(res["scenarios"])
    fig, axes = plt.subplots(len(names), 3, figsize=(15, 4.4 * len(names)), squeeze=False)
    for r, scen in enumerate(names):
        for c, a in enumerate(AXES):
            ax = axes[r, c]
            for row in res["scenarios"][scen]["rows"]:
                x, y = row["control_rate"][a], row["mse_median"][a]
                if x is None or y is None or x <= 0 or y <= 0:
                    continue
                keywords, label = style(row)
                ax.scatter(x, y, **keywords)
                ax.annotate(label, (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.xaxis.set_minor_formatter(NullFormatter())  # a narrow decade's labels overlap
            ax.set_xlabel(f"control rate {a} [{'N m' if a == 'psi' else 'N'}/s]")
            ax.set_ylabel(f"median MSE {a} [{'rad' if a == 'psi' else 'm'}²]")
            ax.set_title(f"{scen}: {a}")
            ax.grid(alpha=0.3, which="both")
    fig.suptitle(title)
    fig.tight_layout()
    report.write_figure(path, fig, dpi=90, colors=64)
    plt.close(fig)
