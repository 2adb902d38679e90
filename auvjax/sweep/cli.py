"""The command line: flags and spec file -> members, devices, memory check, the run, and the printed summary.

Bad input is one line and exit 2 before any device starts; an output folder that cannot be used is one line and
exit 2 before any training; a write that fails at the end is one line and exit 2 (1 for a disk that filled up).
"""
from __future__ import annotations

import argparse
import contextlib
import socket
import sys
import time
from pathlib import Path

import jax

from auvjax import cli, files, tensorboard
from auvjax.metrics import AXES
from auvjax.outcomes import OUTCOMES
from auvjax.rollout import ignored_fields
from auvjax.sweep import devices, outputs
from auvjax.sweep.members import Member, expand
from auvjax.sweep.memory import check_population, gb, mb
from auvjax.sweep.ranking import CONTROLLERS
from auvjax.sweep.run import SweepResult, train_and_write
from auvjax.sweep.spec import (MAX_MEMBERS, MAX_PER_PROGRAM, MAX_SAMPLE_SEED, MAX_SEED, PROG, SELECT, SELECT_STREAM,
                               SweepSpec, format_value, read_spec, resolve, shown)
from auvjax.train import DEFAULT_PRESET, PRESETS, format_paired, percent, preset_config

DISTRIBUTED_FLAGS = ("coordinator_address", "num_processes", "process_id", "coordinator_timeout")
COORDINATOR_TIMEOUT_S = 120.0


def _address(text: str) -> str:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT with a port between 1 and 65535, got {text!r}")
    try:  # at once: an unknown host would otherwise be waited for until --coordinator-timeout
        socket.getaddrinfo(host.strip("[]"), int(port))
    except (socket.gaierror, UnicodeError) as err:
        raise argparse.ArgumentTypeError(f"the host {host!r} does not resolve ({getattr(err, 'strerror', err)})") \
            from None
    return text


def build_parser(base) -> cli.ArgumentParser:
    """The sweep's flags plus every train config flag (for the base config)."""
    from auvjax import sweep

    p = cli.ArgumentParser(prog=PROG, description=sweep.__doc__.splitlines()[0])
    p.add_argument("--preset", default=None, choices=sorted(PRESETS),
                   help=f"base configuration that the other flags modify [default: the spec's, else {DEFAULT_PRESET}]")
    p.add_argument("--spec", default=None, metavar="FILE", help="JSON sweep description (flags given here win)")
    p.add_argument("--grid", action="append", default=[], metavar="NAME=V1,V2",
                   help="grid over a traced field (repeatable: Cartesian product); tuples as a/b/c")
    p.add_argument("--random", action="append", default=[], metavar="NAME=DIST:LOW:HIGH",
                   help="random search over a traced field: uniform, loguniform or choice:V1:V2:...")
    p.add_argument("--num-samples", type=cli.bounded(int, 1, MAX_MEMBERS), default=None, metavar="N",
                   help=f"random samples (each combined with every grid point; 1 to {MAX_MEMBERS}) [default: 1]")
    p.add_argument("--static-grid", action="append", default=[], metavar="NAME=V1,V2",
                   help="grid over a static field: an outer loop over separately compiled programs")
    p.add_argument("--seeds", default=None, metavar="N|S1,S2",
                   help=f"training seeds per setting: a count (1 to {MAX_MEMBERS}, from --seed) or a list "
                        "[default: 1]")
    p.add_argument("--seed", type=cli.bounded(int, 0, MAX_SEED), default=None,
                   help=f"first seed when --seeds is a count (0 to {MAX_SEED}) [default: 0]")
    p.add_argument("--sample-seed", type=cli.bounded(int, 0, MAX_SAMPLE_SEED), default=None,
                   help=f"seed of the random-search draws (0 to {MAX_SAMPLE_SEED}) [default: 0]")
    p.add_argument("--members-per-program", type=cli.bounded(int, 1, MAX_PER_PROGRAM), default=None, metavar="K",
                   help="at most K members per compiled program [default: all]")
    p.add_argument("--max-memory-gb", type=cli.bounded(float, 0.0), default=None, metavar="GB",
                   help="memory assumed available (per device on accelerators, per host on CPU)")
    p.add_argument("--select", choices=SELECT, default=None,
                   help="best-member criterion on the validation stream: mean over x, y, psi of the paired median "
                        "reduction of the whole-horizon (mse) or steady MSE [default: mse]")
    p.add_argument("--out", default=None, help="output folder, which must not hold a sweep already (see --overwrite) "
                                               "[default: runs/sweep-<preset>-<time>]")
    p.add_argument("--overwrite", action="store_true", help="replace the sweep already in --out")
    p.add_argument("--devices", type=cli.bounded(int, 1, 4096), default=None, metavar="K",
                   help="shard the population over the first K devices (1 to 4096; on a CPU the host is split into "
                        "K devices, so K = the number of cores uses them all; the population is padded to a "
                        "multiple of K) [default: every device; a CPU split into one device per core]")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plot", action="store_true", help="skip reduction.png")
    p.add_argument("--tensorboard", default=None, metavar="DIR", help="also write each member's chunk metrics to "
                   "TensorBoard logs in DIR/member-NNNN (the optional extra tensorboard; curves.jsonl stays the "
                   "record)")
    p.add_argument("--dry-run", action="store_true", help="list the members and the memory estimate, train nothing")
    p.add_argument("--distributed", action="store_true",
                   help="several processes (hosts): call jax.distributed.initialize() first and shard the "
                        "population over every process's devices (not with --devices)")
    p.add_argument("--coordinator-address", type=_address, default=None, metavar="HOST:PORT",
                   help="with --distributed: process 0's address [default: JAX_COORDINATOR_ADDRESS, or SLURM / "
                        "Open MPI detection]")
    p.add_argument("--num-processes", type=cli.bounded(int, 1, 65536), default=None, metavar="N",
                   help="with --distributed: how many processes take part")
    p.add_argument("--process-id", type=cli.bounded(int, 0, 65535), default=None, metavar="I",
                   help="with --distributed: this process's index, 0 to N - 1 (0 writes the outputs)")
    p.add_argument("--coordinator-timeout", type=cli.bounded(float, 1.0, 86400.0), default=None, metavar="S",
                   help="with --distributed: give up (exit 2) when not every process has joined after S seconds "
                        f"(1 to 86400) [default: {COORDINATOR_TIMEOUT_S:g}]")
    cli.add_compile_cache_flag(p)
    cli.add_config_flags(p, base)
    return p


def _check_distributed(args: argparse.Namespace) -> None:
    given = [name for name in DISTRIBUTED_FLAGS if getattr(args, name) is not None]
    if given and not args.distributed:
        raise cli.UsageError(f"argument {cli.flag_name(given[0])}: needs --distributed")
    if args.distributed and args.devices is not None:
        raise cli.UsageError("argument --devices: not with --distributed (each process uses the devices it has)")
    if args.num_processes is not None and args.process_id is not None and args.process_id >= args.num_processes:
        raise cli.UsageError(f"argument --process-id: must be between 0 and {args.num_processes - 1} "
                             f"(--num-processes {args.num_processes}), got {args.process_id}")
    if args.coordinator_timeout is None:
        args.coordinator_timeout = COORDINATOR_TIMEOUT_S


def parse(argv) -> tuple[SweepSpec, list[Member], object, argparse.Namespace]:
    """Flags (and --spec) -> (spec, members, base config, args); bad input exits 2 with one line."""
    pre = cli.ArgumentParser(prog=PROG, add_help=False)
    pre.add_argument("--preset", default=None, choices=sorted(PRESETS))
    pre.add_argument("--spec", default=None)
    known, _ = pre.parse_known_args(argv)
    try:
        data = read_spec(known.spec) if known.spec else {}
        preset = known.preset or data.get("preset", DEFAULT_PRESET)
        if not isinstance(preset, str) or preset not in PRESETS:
            raise cli.UsageError(f"argument --spec: preset: expected one of {', '.join(sorted(PRESETS))}, got "
                                 f"{shown(preset)}")
        args = build_parser(preset_config(preset)).parse_args(argv)
        _check_distributed(args)
        spec, base = resolve(data, args, preset)
        members = expand(spec, base)
    except cli.UsageError as err:
        cli.fail(PROG, str(err))
    ignored = [ignored_fields(m.cfg.env.sim) for m in members]  # a base flag that every member would ignore
    cli.refuse_ignored(PROG, args, {k: v for k, v in ignored[0].items() if all(k in i for i in ignored)})
    return spec, members, base, args


def main(argv=None) -> int:
    """CLI entry point."""
    argv = sys.argv[1:] if argv is None else list(argv)
    spec, members, _, args = parse(argv)
    if args.out is not None and not args.out.strip():
        cli.fail(PROG, "argument --out: expected a folder, got an empty string")
    tensorboard.check(PROG, "--tensorboard", args.tensorboard)
    cli.use_compile_cache(args.compile_cache, PROG)
    mesh = devices.population_mesh(args)  # before any other JAX operation
    lead = jax.process_index() == 0
    out = Path(args.out if args.out is not None else f"runs/sweep-{spec.preset}-{time.strftime('%Y%m%d-%H%M%S')}")
    try:
        estimate = check_population(members, spec.members_per_program, mesh, args.max_memory_gb)
        refused = None
    except cli.UsageError as err:
        refused = str(err)
    if not devices.everyone(refused is None):
        cli.fail(PROG, refused or "another process refused the population (see its error)")
    plan_line = (f"sweep: {len(members)} members ({len({m.setting for m in members})} settings x {len(spec.seeds)} "
                 f"seeds) in {estimate['programs']} program(s) on {mesh.size} device(s) "
                 f"({jax.process_count()} process(es)); "
                 f"largest program ~{gb(estimate['need'])} ({mb(estimate['total'])} per member) of "
                 f"{gb(estimate['available'])} available -> {out}")
    if args.dry_run:
        if lead:
            print(plan_line, file=sys.stderr)
            for m in members:
                print(f"member {m.index}: setting {m.setting} group {m.group} seed {m.seed} "
                      + " ".join(f"{k}={format_value(v)}" for k, v in m.values.items()))
        return 0
    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(outputs.claim(out if lead else None, args.overwrite, devices.everyone))
        except files.OutputError as err:
            cli.fail(PROG, f"argument --out: {err}")
        if lead:
            print(plan_line, file=sys.stderr)
        with cli.writing(PROG, "--out"):
            result = train_and_write(spec, members, mesh, out if lead else None, not args.no_progress,
                                     not args.no_plot, args.tensorboard)
    if lead:
        print(format_summary(result, members, spec.select))
        print(f"{len(members)} members in {result.seconds:.1f} s; wrote {out}/members.csv, members.json, "
              f"settings.csv, settings.json, curves.jsonl, best_config.json, best/, sweep.json"
              + ("" if args.no_plot else " and reduction.png"))
    return 0


def _ci(low, high) -> str:
    return "" if low is None else f"[{100 * low:+.1f}, {100 * high:+.1f}]"


def format_summary(result: SweepResult, members: list[Member], select: str = "mse", top: int = 10) -> str:
    """The settings ranked on the validation stream (top ones) with 95% CIs and which of them cannot be told apart
    from the best, then the best member's test-stream numbers, as text."""
    kind = "median" if select == "mse" else "median_steady"
    mark = {True: "~", False: "", None: "?"}
    lines = [f"settings ranked on the {SELECT_STREAM} stream: fewest extra LRL divergences (extra div, per seed), "
             f"then the mean over seeds of the score (mean over {', '.join(AXES)} of the paired median MSE "
             f"reduction, {'whole horizon' if select == 'mse' else 'steady window'}); 95% CIs over seeds (Student "
             "t); diff = score minus the best setting's, paired by seed; * = the best, ~ = cannot be told apart "
             "from it (the diff's CI includes 0), ? = no CI (one seed)",
             f"{'rank':>4} {'setting':>7} {'seeds':>5} {'score':>8} {'95% CI':>19} {'median':>8} {'diff':>8} "
             f"{'95% CI':>19}   {'extra div':>9} " + " ".join(f"{'red ' + a:>7}" for a in AXES) + "  values"]
    for s in result.ranked[:top]:
        flag = "*" if s["rank"] == 1 else mark[s["indistinguishable_from_best"]]
        vals = " ".join(f"{k}={format_value(v)}" for k, v in members[s["members"][0]].values.items()) or "(base)"
        lines.append(f"{s['rank']:>4} {s['setting']:>7} {len(s['seeds']):>5} {percent(s['score_mean']):>8} "
                     f"{_ci(s['score_low'], s['score_high']):>19} {percent(s['score_median']):>8} "
                     f"{percent(s['diff_mean']):>8} {_ci(s['diff_low'], s['diff_high']):>19} "
                     f"{flag:1} {s['extra_diverged']:>9.2f} "
                     + " ".join(f"{percent(s[f'red_{kind}_{a}']):>7}" for a in AXES) + f"  {vals}")
    if len(result.ranked) > top:
        lines.append(f"... {len(result.ranked) - top} more settings in settings.csv")
    others = result.ranked[1:]
    tied = sum(1 for s in others if s["indistinguishable_from_best"])
    unknown = sum(1 for s in others if s["indistinguishable_from_best"] is None)
    if unknown == len(others) and others:
        lines.append("no confidence intervals with one seed per setting: the ranking cannot be told from noise "
                     "(use --seeds 3 or more)")
    elif others:
        lines.append(f"{tied} of the other {len(others)} settings cannot be told apart from the best: "
                     + ("their order is noise at this number of seeds (more seeds narrow the CIs)" if tied else
                        "every other setting is worse beyond its 95% CI"))
    b, t = result.best, result.best_test
    m = members[b["member"]]
    lines.append(f"best member {b['member']} (setting {b['setting']}, seed {b['seed']}): "
                 + (" ".join(f"{k}={format_value(v)}" for k, v in m.values.items()) or "(base config)")
                 + f"; {SELECT_STREAM} score {percent(b['score'])}")
    lines.append(f"best member on its {t['stream']} stream ({t['L']['num_rollouts']} rollouts, never used to choose):")
    lines.append(format_paired(t["paired"]))
    lines += [f"  outcomes {c}: " + ", ".join(f"{o} {t[c]['outcomes'][o]}" for o in OUTCOMES) for c in CONTROLLERS]
    return "\n".join(lines)
