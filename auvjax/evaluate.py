"""Evaluate a trained run again, on the stream you name: L, LRL and the oracle on the same scenarios.

    python -m auvjax.evaluate RUN [--stream validation|test] [--eval-rollouts N] [--json PATH]

The run's own config and seed; the scenarios are `stream_key(seed, stream)`, so `--stream test` repeats what
`python -m auvjax.train` wrote to eval.json (same numbers), and `--stream validation` is the stream to look at while
choosing (a preset, a weight, a stopping point). Prints the tracking and control-quality tables and the paired
reductions; `--json` writes the same result (`auvjax.evaluation.comparison` with `oracle`) to a file.
"""
from __future__ import annotations

import sys
from pathlib import Path

from auvjax import checkpoint, cli, files, report

PROG = "python -m auvjax.evaluate"


def parse(argv):
    """Command-line options; a folder without a trained run is one line and exit 2."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("run", metavar="RUN", help="a run folder written by python -m auvjax.train")
    p.add_argument("--stream", choices=("validation", "test"), default="validation",
                   help="key stream of the scenarios [validation]")
    p.add_argument("--eval-rollouts", type=cli.bounded(int, 1, 1 << 20), default=None,
                   help="scenarios (1 to 1048576) [the run's --eval-rollouts]")
    p.add_argument("--json", default=None, metavar="PATH", help="also write the result as JSON to PATH")
    cli.add_compile_cache_flag(p)
    args = p.parse_args(argv)
    # the output first: writable (its folder created), before any work
    args.json = cli.output_file(PROG, "--json", args.json) if args.json is not None else None
    try:
        run = files.check_length(args.run)
    except files.OutputError as err:
        p.error(f"argument RUN: {err}")
    if not (run / checkpoint.CHECKPOINT).exists():
        p.error(f"argument RUN: no {checkpoint.CHECKPOINT} in {run}")
    return args


def main(argv=None) -> int:
    """CLI entry point."""
    args = parse(sys.argv[1:] if argv is None else argv)
    cli.use_compile_cache(args.compile_cache, PROG)
    json_path = args.json
    from auvjax.evaluation import compare, eval_sim
    from auvjax.rollout import check_memory
    from auvjax.streams import stream_key
    from auvjax.train import format_report

    try:
        policy = checkpoint.load_policy(args.run)
        seed = checkpoint.load_run(Path(args.run))["seed"]
    except files.FileFormatError as err:
        cli.fail(PROG, f"argument RUN: {err}")
    cfg = policy.config
    n = args.eval_rollouts or cfg.eval_rollouts
    try:  # L, LRL and the oracle: three batches of n rollouts
        check_memory(eval_sim(cfg.env, cfg.eval_horizon), n, "--eval-rollouts", batches=3)
    except cli.UsageError as err:
        cli.fail(PROG, str(err))
    result = compare(cfg.env, cfg.td3, policy.actor_params, stream_key(seed, args.stream), n, cfg.eval_horizon,
                     oracle=True)
    result.update(seed=seed, stream=args.stream, run=str(args.run))
    print(format_report(result))
    print(f"{args.stream} stream of seed {seed}, {n} rollouts")
    if json_path is not None:
        with cli.writing(PROG, "--json", json_path):
            report.write(json_path, result)
        print(f"wrote {json_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
