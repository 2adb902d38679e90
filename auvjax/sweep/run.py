"""Running a sweep: memory check, folder claim, every program trained and evaluated on validation, the settings
ranked, the winner evaluated on its test stream, the outputs written (process 0)."""
from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import jax
import numpy as np

from auvjax import files, sharding, tensorboard
from auvjax.evaluation import compare
from auvjax.streams import stream_key
from auvjax.sweep import outputs
from auvjax.sweep.devices import everyone
from auvjax.sweep.members import Member, programs
from auvjax.sweep.memory import check_population, plan_sizes
from auvjax.sweep.population import Program, evaluation_results, train_population
from auvjax.sweep.ranking import member_row, select_best
from auvjax.sweep.spec import REPORT_STREAM, SweepSpec, format_value
from auvjax.train import Progress


@dataclasses.dataclass
class SweepResult:
    """What `run_sweep` returns: one row per member, per-member actor params and validation eval, the best member
    (chosen on validation), its test-stream eval `best_test` (None on processes other than 0), the ranked settings
    (`ranking.rank_settings`)."""

    rows: list
    actors: dict
    evals: list
    best: dict
    best_test: dict
    ranked: list
    seconds: float


def report_eval(m: Member, actor_params) -> dict:
    """`evaluation.compare` of a member on its seed's test stream, plus "stream"."""
    cfg = m.cfg
    return {**compare(cfg.env, cfg.td3, actor_params, stream_key(m.seed, REPORT_STREAM), cfg.eval_rollouts,
                      cfg.eval_horizon), "stream": REPORT_STREAM}


def run_sweep(spec: SweepSpec, members: list[Member], out: Path | None = None, mesh=None, progress: bool = False,
              max_memory_gb: float | None = None, plot: bool = True, overwrite: bool = False) -> SweepResult:
    """Check the memory, then with `out` claim that folder on process 0 before any work (`outputs.claim`:
    `files.OutputError` if it cannot, e.g. an earlier sweep there without `overwrite`), then `train_and_write`."""
    mesh = sharding.population_mesh() if mesh is None else mesh
    check_population(members, spec.members_per_program, mesh, max_memory_gb)
    out = Path(out) if out is not None and jax.process_index() == 0 else None
    with outputs.claim(out, overwrite, everyone):
        return train_and_write(spec, members, mesh, out, progress, plot)


def train_and_write(spec: SweepSpec, members: list[Member], mesh, out: Path | None = None, progress: bool = False,
                    plot: bool = True, tb_dir: str | None = None) -> SweepResult:
    """Train and evaluate every member, program by program, rank, evaluate the winner on its test stream, and
    write the outputs into the claimed folder `out` (None on processes other than 0: nothing written); with
    `tb_dir`, each member's chunks also go to TensorBoard logs in tb_dir/member-NNNN."""
    plan = programs(members, spec.members_per_program)
    sizes = plan_sizes(plan, mesh)
    progress = progress and jax.process_index() == 0
    bar = Progress(sum(p[0].cfg.num_chunks for p in plan), 0, progress)
    compiled: dict[int, Program] = {}
    rows, evals, actors, where = [], [], {}, {}
    t_start = time.perf_counter()
    log = open(out / outputs.CURVES, "a") if out is not None else None
    boards = tensorboard.Boards(tb_dir if out is not None else None)
    try:
        for pi, prog_members in enumerate(plan):
            group = prog_members[0].group
            if group not in compiled:
                compiled[group] = Program(prog_members[0].cfg, mesh)
            program = compiled[group]
            n = len(prog_members)
            if progress:
                print(f"program {pi + 1}/{len(plan)}: {n} members (padded to {sizes[group]}) on {mesh.size} "
                      "device(s)" + "".join(f", {k}={format_value(v)}" for k, v in prog_members[0].values.items()
                                            if k in spec.static_grid), file=sys.stderr)
            t0 = time.perf_counter()

            def on_chunk(c, metrics, state, prog_members=prog_members, program=program, pi=pi):
                wall = time.perf_counter() - t_start
                if log is not None:
                    steps = (c + 1) * program.cfg.chunk_steps
                    for i, m in enumerate(prog_members):
                        row = {"member": m.index, "program": pi, "chunk": c, "vector_steps": steps, "wall_s": wall,
                               **{k: float(v[i]) for k, v in metrics.items()}}
                        files.append_jsonl(log, row)
                        boards.write(row, f"member-{m.index:04d}")
                summary = {k: float(np.mean(v)) for k, v in metrics.items()}
                summary["diverged"] = float(np.sum(metrics["diverged"]))
                bar.update(summary)

            state, cfgs, seeds, history = train_population(program, prog_members, sizes[group], on_chunk)
            train_s = time.perf_counter() - t0
            results = evaluation_results(program, state, seeds, cfgs, n)
            host = program.host_state(state)
            del state
            for i, (m, res) in enumerate(zip(prog_members, results)):
                train = {"train_reward": float(history[-1]["reward"][i]),
                         "train_diverged": float(sum(h["diverged"][i] for h in history)),
                         "train_seconds_per_member": train_s / n, "program": pi}
                rows.append(member_row(m, res, train, spec.select))
                evals.append(res)
                actors[m.index] = jax.tree.map(lambda x, i=i: np.asarray(x[i]), host.agent.actor_params)
                where[m.index] = (program, host, i)
    finally:
        if log is not None:
            log.close()
        boards.close()
    seconds = time.perf_counter() - t_start
    best, ranked = select_best(rows)
    by_member = {r["member"]: r for r in rows}
    for s in ranked:  # each member row says how its setting fared
        for index in s["members"]:
            by_member[index].update(setting_rank=s["rank"],
                                    indistinguishable_from_best=s["indistinguishable_from_best"])
    lead = jax.process_index() == 0  # the test-stream evaluation is process 0's alone (it prints and writes)
    best_test = report_eval(members[best["member"]], actors[best["member"]]) if lead else None
    result = SweepResult(rows, actors, evals, best, best_test, ranked, seconds)
    if out is not None:
        program, host, i = where[best["member"]]
        outputs.write_outputs(out, spec, members, result, program.member_state(host, i), mesh, plot)
    return result
