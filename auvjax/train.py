"""Train a TD3 compensator on top of the backstepping law: `python -m auvjax.train [--preset NAME] [flags]`.

Writes config.json, run.json (seed), metrics.jsonl (one line per chunk), a checksummed checkpoint after every
chunk (with the replay buffer unless --no-save-buffer) and at the end eval.json (L against LRL on the seed's test
stream: outcomes, medians, paired ratios) with figures. Training draws come from the seed's train stream
(`auvjax.streams`). `--resume DIR` continues a run bit for bit; an existing run is never replaced without
`--overwrite`; the folder is locked while a run uses it; every file is written atomically (`auvjax.files`).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import jax

from auvjax import checkpoint, cli, config, entry, files, report, residual, tensorboard
from auvjax.evaluation import compare, traces
from auvjax.metrics import AXES
from auvjax.presets import DEFAULT_PRESET, PRESETS, preset_config  # noqa: F401 (re-exported)
from auvjax.rollout import format_control, format_table
from auvjax.streams import stream_key
from auvjax.rollout import ignored_fields, validate as validate_sim
from auvjax.trainer import TrainConfig, compile_trainer, make_trainer
from auvjax.trainer import validate as validate_train

METRICS = "metrics.jsonl"
EVAL = "eval.json"
SIZING = "sizing.json"  # how --scale-from-base / --reward-from-base sized the run (auvjax/residual.py)


class Progress:
    """A one-line progress bar with ETA and the chunk's key metrics (on stderr)."""

    def __init__(self, total: int, done: int = 0, enabled: bool = True):
        self.total, self.done, self.enabled = total, done, enabled
        self.start, self.start_done = time.perf_counter(), done

    def update(self, metrics: dict) -> None:
        """Advance one chunk and redraw."""
        self.done += 1
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.start
        rate = (self.done - self.start_done) / max(elapsed, 1e-9)
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        width = 24
        fill = int(width * self.done / self.total)
        bar = "#" * fill + "." * (width - fill)
        text = (f"[{bar}] {self.done}/{self.total} {elapsed:6.1f}s ETA {eta:6.1f}s | reward {metrics['reward']:.3f} "
                f"mse x {metrics['mse_x']:.3g} y {metrics['mse_y']:.3g} psi {metrics['mse_psi']:.3g} | "
                f"critic {metrics['critic_loss']:.3g} Q {metrics['q_mean']:.3g} diverged {int(metrics['diverged'])}")
        end = "\n" if self.done == self.total or not sys.stderr.isatty() else ""
        print("\r" + text, end=end, file=sys.stderr, flush=True)


RUN_FILES = (checkpoint.CONFIG, checkpoint.CHECKPOINT, checkpoint.RUN, METRICS, EVAL)


def holds_run(out: Path) -> bool:
    """Whether `out` holds a run worth keeping: a checkpoint or an evaluation (a run stopped before its first
    checkpoint has saved nothing, so a fresh run may take the folder without --overwrite)."""
    return any((Path(out) / name).exists() for name in (checkpoint.CHECKPOINT, EVAL))


def _directory(text: str, flag: str, prog: str) -> Path:
    if not text.strip():
        cli.fail(prog, f"argument {flag}: expected a folder, got an empty string")
    try:
        return files.check_length(text)
    except files.OutputError as err:
        cli.fail(prog, f"argument {flag}: {err}")


def parse(argv):
    """Parse flags into (config, options); bad input (flags, or a broken run to resume) exits 2 with one line."""
    pre = cli.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default=DEFAULT_PRESET, choices=sorted(PRESETS))
    known, _ = pre.parse_known_args(argv)
    base = preset_config(known.preset)
    parser = cli.ArgumentParser(prog="python -m auvjax.train", description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default=DEFAULT_PRESET, choices=sorted(PRESETS),
                        help=f"starting configuration that the other flags modify [default: {DEFAULT_PRESET}]")
    parser.add_argument("--seed", type=cli.bounded(int, 0, 2**31 - 1),
                        default=None, help="PRNG seed (0 to 2147483647) [default: 0]")
    parser.add_argument("--out", default=None, help="output folder, which must not hold a run already (see "
                        "--overwrite) [default: runs/<preset>-<seed>-<time>]")
    parser.add_argument("--overwrite", action="store_true", help="replace the run already in --out")
    parser.add_argument("--resume", default=None, metavar="DIR",
                        help="continue the run in DIR from its last checkpoint (its config and seed are used)")
    parser.add_argument("--no-save-buffer", action="store_true", help="leave the replay buffer out of the "
                        "checkpoints (smaller files; a resumed run then restarts from an empty buffer and is not "
                        "bit-exact)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--tensorboard", default=None, metavar="DIR", help="also write each chunk's metrics to "
                        "TensorBoard logs in DIR (the optional extra tensorboard; metrics.jsonl stays the record)")
    cli.add_compile_cache_flag(parser)
    cli.add_config_flags(parser, base)
    args = parser.parse_args(argv)
    tensorboard.check(parser.prog, "--tensorboard", args.tensorboard)
    if args.resume is not None:
        given = [k for k, v in vars(args).items() if k.startswith("cfg__") and v is not None]
        given = [cli.flag_name(given[0].split("__")[-1])] if given else []
        given += [flag for flag, on in (("--seed", args.seed is not None), ("--out", args.out is not None),
                                        ("--overwrite", args.overwrite), ("--no-save-buffer", args.no_save_buffer),
                                        ("--preset", any(a.startswith("--preset") for a in argv))) if on]
        if given:
            cli.fail(parser.prog, f"argument --resume: {given[0]} cannot be combined with --resume (the run's own "
                     "config, seed and folder are used)")
        out = _directory(args.resume, "--resume", parser.prog)
        if not any((out / name).exists() for name in (checkpoint.CHECKPOINT, checkpoint.CONFIG)):
            cli.fail(parser.prog, f"argument --resume: no {checkpoint.CHECKPOINT} in {out} (nothing to resume: start "
                     f"the run again with --out {out})")
        try:  # the one check every reader of a run folder makes
            run = checkpoint.check_run(out)
        except files.FileFormatError as err:
            cli.fail(parser.prog, f"argument --resume: {err}")
        cfg, args.seed = run.config, run.seed
    else:
        cfg = cli.config_from_args(base, args)
        args.seed = 0 if args.seed is None else args.seed
        out = _directory(args.out, "--out", parser.prog) if args.out is not None else \
            Path(f"runs/{args.preset}-{args.seed}-{time.strftime('%Y%m%d-%H%M%S')}")
        if not args.overwrite and holds_run(out):
            cli.fail(parser.prog, f"argument --out: {out} already holds a run (continue it with --resume {out}, or "
                     "replace it with --overwrite)")
        try:
            config.check_fields(cfg, TrainConfig())
            validate_train(cfg)
            validate_sim(cfg.env.sim)
        except (ValueError, cli.UsageError) as err:
            cli.fail(parser.prog, str(err))
        cli.refuse_ignored(parser.prog, args, ignored_fields(cfg.env.sim))
    try:
        files.ensure_dir(out)
    except files.OutputError as err:
        cli.fail(parser.prog, f"argument {'--resume' if args.resume is not None else '--out'}: {err}")
    args.out = out
    return cfg, args


def _truncate_log(path: Path, chunks_done: int) -> None:
    """Keep the log lines of the chunks the checkpoint holds (a killed run may have logged one more)."""
    rows = [r for r in files.read_jsonl(path) if isinstance(r, dict) and r.get("chunk", chunks_done) < chunks_done]
    files.write_text(path, "".join(files.dumps(r, indent=None) + "\n" for r in rows))


def run(cfg: TrainConfig, out: Path | str, seed: int, resume: bool = False, save_buffer: bool = True,
        progress: bool = True, tb_dir: str | None = None, sizing: dict | None = None) -> dict:
    """Train (or continue) in `out`, evaluate L against LRL, write all outputs (each chunk's metrics also to
    TensorBoard logs in `tb_dir`, when given); returns the evaluation.

    The folder is locked while the run uses it. A fresh run writes `sizing` (how `residual.size_to_base` sized
    `cfg`) to sizing.json, or removes an overwritten run's. Each chunk appends its metrics line, then writes the
    checkpoint (atomically); a resume drops log lines past the checkpoint, so the log always matches the state.
    """
    out = files.ensure_dir(out)
    with files.RunLock(out):
        if not resume and sizing is not None:
            files.write_json(out / SIZING, sizing)
        elif not resume:
            (out / SIZING).unlink(missing_ok=True)
        print(f"training {cfg.total_steps} vector steps x {cfg.num_envs} envs, {cfg.num_chunks} chunks -> {out}",
              file=sys.stderr)
        trainer = make_trainer(cfg)
        t_start = time.perf_counter()
        files.remove_temporaries(out, RUN_FILES)  # left by a write its process did not live to finish
        init, chunk, _ = compile_trainer(trainer, stream_key(seed, "train"), cfg)
        state = init(stream_key(seed, "train"), cfg)
        if resume:
            save_buffer = checkpoint.load_run(out)["save_buffer"]
            if (out / checkpoint.CHECKPOINT).exists():
                state = checkpoint.restore(out, state)
                if not save_buffer and int(state.step) < cfg.total_steps:
                    print(f"warning: {out} was saved without its replay buffer (--no-save-buffer): the resumed run "
                          "restarts from an empty buffer, so it is NOT identical to an uninterrupted run",
                          file=sys.stderr)
            else:
                print(f"note: {out} was stopped before its first checkpoint: training from the start",
                      file=sys.stderr)
        else:
            for name in RUN_FILES:
                (out / name).unlink(missing_ok=True)
            checkpoint.save_config(out, cfg, seed, save_buffer)  # so a run stopped before its first checkpoint resumes
        done = int(state.step) // cfg.chunk_steps
        _truncate_log(out / METRICS, done)
        bar = Progress(cfg.num_chunks, done, progress)
        warned = False
        saver = checkpoint.BackgroundSaver()
        board = tensorboard.Boards(tb_dir)
        try:
            with open(out / METRICS, "a") as log:
                for i in range(done, cfg.num_chunks):
                    state, metrics = chunk(state, cfg)
                    metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
                    metrics.update(chunk=i, vector_steps=int(state.step), wall_s=time.perf_counter() - t_start)
                    files.append_jsonl(log, metrics)
                    board.write(metrics)
                    saver.save(out, state, cfg, include_buffer=save_buffer, seed=seed)
                    if metrics["skipped_updates"] and not warned:
                        print(f"\nwarning: chunk {i} skipped {int(metrics['skipped_updates'])} TD3 updates with a "
                              "non-finite loss or gradient (the parameters kept their last finite values; see "
                              f"skipped_updates in {METRICS})", file=sys.stderr)
                        warned = True
                    bar.update(metrics)
                    entry.check_stop()
        finally:  # a write in flight ends before the folder is unlocked, even when the loop was interrupted
            saver.join()
            board.close()
        saver.wait()
        entry.check_stop()
        train_s = time.perf_counter() - t_start
        result = compare(cfg.env, cfg.td3, state.agent.actor_params, stream_key(seed, "test"), cfg.eval_rollouts,
                         cfg.eval_horizon, oracle=True)
        result.update(train_seconds=train_s, seed=seed, stream="test")
        report.write(out / EVAL, result)
        write_figures(cfg, state.agent.actor_params, seed, out)
    return result


def write_figures(cfg: TrainConfig, actor_params, seed: int, out: Path) -> None:
    """components.png, errors.png and forces.png of one held-out rollout under L and LRL."""
    from auvjax.plots import plot_errors, plot_forces, plot_trajectory

    tr = traces(cfg.env, cfg.td3, actor_params, stream_key(seed, "test"), cfg.eval_horizon)
    plot_trajectory(None, out / "components.png", "L (nominal) vs LRL (nominal + TD3)", others=tr)
    plot_errors(tr, out / "errors.png", "tracking errors e = eta - eta_d")
    plot_forces(tr["LRL"], out / "forces.png", cfg.env.sim.plant.tau_max, "LRL forces")


def continue_hint(out: Path | None) -> str:
    """What a stopped run in `out` (None: not chosen yet) has kept and how to go on, for its last line."""
    if out is None:
        return "nothing was saved"
    if (out / checkpoint.CHECKPOINT).exists():
        return f"the last complete checkpoint is kept: continue with --resume {out}"
    if (out / checkpoint.CONFIG).exists() and (out / checkpoint.RUN).exists():
        return f"no checkpoint was written yet: --resume {out} starts it again from the beginning"
    return "nothing was saved: run the same command again"


def main(argv=None) -> int:
    """CLI entry point; SIGINT and SIGTERM (`entry.Stopped`) end in one line and exit 130 / 143."""
    prog, out = "python -m auvjax.train", None
    try:
        cfg, args = parse(sys.argv[1:] if argv is None else argv)
        cli.use_compile_cache(args.compile_cache, prog)
        out, seed, sizing = args.out, args.seed, None
        if args.resume is None and residual.sizes_to_base(cfg):  # resolved once: config.json holds the sized values
            try:
                cfg, sizing = residual.size_to_base(cfg, seed, cfg.eval_rollouts)
            except ValueError as err:
                cli.fail(prog, f"argument --scale-from-base: {err}")
            print(f"sized to the base law on the validation stream: action scale {cfg.env.action_scale}, q_weight "
                  f"{cfg.env.q_weight} ({out / SIZING})", file=sys.stderr)
        result = run(cfg, out, seed, resume=args.resume is not None, save_buffer=not args.no_save_buffer,
                     progress=not args.no_progress, tb_dir=args.tensorboard, sizing=sizing)
        entry.check_stop()  # a stop whose first raise was swallowed
    except entry.Stopped as stop:
        entry.said_how_it_stopped()
        print(f"{chr(10) if sys.stderr.isatty() else ''}{prog}: stopped by {stop.signal}; {continue_hint(out)}",
              file=sys.stderr)
        return stop.code
    except files.FileFormatError as err:  # e.g. a checkpoint of another config
        cli.fail(prog, f"argument --resume: {err}")
    except files.OutputError as err:  # e.g. the folder is locked by another run
        cli.fail(prog, f"argument {'--resume' if args.resume is not None else '--out'}: {err}")
    except OSError as err:  # the disk filled or went away mid-run: the last checkpoint is intact
        print(f"{prog}: error: writing {out} failed ({err.strerror or err}); {continue_hint(out)}", file=sys.stderr)
        return 1
    print(format_report(result))
    print(f"test stream of seed {seed}, {cfg.eval_rollouts} rollouts; training {result['train_seconds']:.1f} s; "
          f"wrote {out}/{EVAL} and figures")
    return 0


def percent(x) -> str:
    """A fraction as a signed percentage with one decimal, 'n/a' for None."""
    return "n/a" if x is None else f"{100 * x:+.1f}%"


def format_report(result: dict) -> str:
    """An evaluation (`auvjax.evaluation.compare` with the oracle) as text: the tracking and control-quality tables
    of L, LRL and the oracle, then the paired reductions."""
    rows = {name: result[name] for name in ("L", "LRL", "oracle")}
    return "\n".join([format_table(rows), format_control(rows), format_paired(result["paired"])])


def format_paired(pair: dict) -> str:
    """The paired L -> LRL reductions (median of per-rollout ratios, and of means) as text."""
    line = lambda block, key: "  ".join(f"{a} {percent(block[key][a])}" for a in AXES)
    return (f"paired over {pair['n']} scenarios ({pair['excluded']} left out: diverged under L or LRL)\n"
            f"  reduction, median of per-rollout ratios   mse: {line(pair, 'reduction_median')}   "
            f"steady: {line(pair['steady'], 'reduction_median')}\n"
            f"  reduction of the means                    mse: {line(pair, 'reduction_of_means')}   "
            f"steady: {line(pair['steady'], 'reduction_of_means')}")


if __name__ == "__main__":
    raise SystemExit(main())
