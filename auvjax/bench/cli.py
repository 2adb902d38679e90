"""Benchmarks: `python -m auvjax.bench {sim,train} [--quick] [--out FILE] [flags]`.

`sim` measures closed-loop env-steps/s (rollouts x steps / wall seconds, best of several runs after a warm-up
compile) of `rollout.make_rollout` on the paper case (paper disturbance, start on the reference, dt 0.1, float32,
reduced metrics) at several batch sizes N, on one device and with the batch split over `--devices` devices (on a
CPU: the host split into one device per core, the default), and of the plain NumPy loop in
`experiments/numpy_reference.py` on the same closed loop; it checks that one NumPy and one JAX trajectory agree and
compares the split batch's metrics with one device's (same bits, max relative difference), and writes a JSON report.

`train` measures the default trainer (the seconds to build its init and chunk as the CLI does, and whether they
were compiled or loaded whole from the executable cache; env-steps/s, updates/s), TD3 updates/s and achieved
GFLOP/s at 256x256 networks and batch 256 against a plain matmul chain of the critic's shapes, and the time to quality
per seed (`--seeds`, default 100,101,102): training wall seconds (compile included, evaluation excluded) until,
on the seed's validation stream, the paired steady-window reduction of means beats the paper's on every axis and
LRL loses no more rollouts (diverged or heading_lost) than L; the seed's test stream, evaluated once at that chunk,
gives the reported reductions and outcomes (`auvjax.streams`: the stop never sees the test stream). The time to
quality runs twice, each time in a fresh process (`bench ttq`) sharing one temporary compilation cache: per seed,
`cold_s` is the training wall time at the stop with the cache empty, `warm_s` with it filled by the first run
(`reached_s`, None when never reached, is the cold run's). `--ttq-out PATH` writes
that part alone as strict JSON (seeds, stop_stream, report_stream, criterion, per_seed, summary, eval_rollouts,
environment, command).

`ttq` is the time to quality alone, in its own process, with the compilation cache `--compile-cache` names.

Every `--out` is checked writable before any work (one line naming the flag and exit 2 otherwise); every report is
strict JSON written atomically (`auvjax.files`). Every subcommand takes `--compile-cache DIR|off`
(`cli.use_compile_cache`).

Subcommands are registered in `COMMANDS` (name -> Command(help, add_arguments, run)); add one there. Each
subcommand's flags are defined beside it: `add_sim_arguments` in auvjax/bench/sim.py, `add_train_arguments` and
`add_ttq_arguments` in auvjax/bench/train.py.
"""
from __future__ import annotations

import argparse
import shlex
import sys
from dataclasses import dataclass
from typing import Callable

from auvjax import cli
from auvjax.bench.sim import add_sim_arguments, run_sim
from auvjax.bench.train import add_train_arguments, add_ttq_arguments, bench_train, run_ttq
from auvjax.gym_bench import add_gym_arguments, run_gym


@dataclass(frozen=True)
class Command:
    """One subcommand: its help line, a function adding its flags to a subparser, and `run(args) -> exit code`."""

    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


COMMANDS: dict[str, Command] = {
    "sim": Command("closed-loop env-steps/s: JAX make_rollout vs a NumPy per-step loop", add_sim_arguments, run_sim),
    "train": Command("trainer env-steps/s and updates/s, TD3 256x256 updates/s and GFLOP/s, and per seed the time "
                     "to the paper's reductions (stop on the validation stream, report the test stream)",
                     add_train_arguments, bench_train),
    "ttq": Command("the time to the paper's reductions alone, in this process, with the compilation cache of "
                   "--compile-cache (`train` runs it twice in fresh processes: cold and warm)", add_ttq_arguments,
                   run_ttq),
    "gym": Command("the Gymnasium vector env's steps/s against the raw jitted env and a scanned loop (extra gym)",
                   add_gym_arguments, run_gym),
}



def main(argv=None) -> int:
    """CLI entry point: dispatch to the named subcommand."""
    parser = cli.ArgumentParser(prog="python -m auvjax.bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, command in COMMANDS.items():
        subparser = sub.add_parser(name, help=command.help, description=command.help)
        command.add_arguments(subparser)
        cli.add_compile_cache_flag(subparser)
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    args.command_line = shlex.join(["python", "-m", "auvjax.bench", *argv])
    args.compile_cache_dir = cli.use_compile_cache(args.compile_cache, f"{parser.prog} {args.command}")
    return COMMANDS[args.command].run(args)

