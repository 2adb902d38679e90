"""Benchmarks: `python -m auvjax.bench {sim,train,ttq} [--quick] [--out FILE] [flags]`.

The command line, its registry of subcommands and what each measures: `cli`; the subcommands with their flags:
`sim` (closed-loop env-steps/s against NumPy) and `train` (`train` and `ttq`: trainer throughput, update speed, time
to quality); what every report records about the machine, and how it is written: `report`. The names below are
re-exported for the studies in experiments/ that reuse them.
"""
from auvjax.bench.cli import COMMANDS, Command, main
from auvjax.bench.report import cpu_model, environment, load_average, write_json
from auvjax.bench.sim import check_agreement
from auvjax.bench.train import (CRITERION, PAPER_REDUCTION, TTQ_SEEDS, _seed_list, add_train_arguments,
                                add_ttq_arguments, beats_paper, cold_warm_time_to_quality, format_seed, quick_config,
                                time_to_quality, time_to_quality_report, ttq_rollouts, write_time_to_quality)

__all__ = ["COMMANDS", "CRITERION", "Command", "PAPER_REDUCTION", "TTQ_SEEDS", "_seed_list", "add_train_arguments",
           "add_ttq_arguments", "beats_paper", "check_agreement", "cold_warm_time_to_quality", "cpu_model",
           "environment", "format_seed", "load_average", "main", "quick_config", "time_to_quality",
           "time_to_quality_report", "ttq_rollouts", "write_json", "write_time_to_quality"]
