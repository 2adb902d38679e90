"""Train a TD3 compensator on top of the backstepping law: `python -m auvjax.train [--preset NAME] [flags]`.

Writes config.json, metrics.jsonl (one line per chunk), a checkpoint after every chunk, and at the end
eval.json (L against LRL on the seed's test stream: outcomes, medians, paired ratios) with figures. Training draws
come from the seed's train stream (`auvjax.streams`). `--resume DIR` continues a run.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jax

from auvjax import checkpoint, cli, config
from auvjax.evaluation import compare, traces
from auvjax.metrics import AXES
from auvjax.rollout import format_control, format_table
from auvjax.streams import stream_key
from auvjax.rollout import validate as validate_sim
from auvjax.trainer import TrainConfig, make_trainer
from auvjax.trainer import validate as validate_train

# Presets: field name -> value, applied on top of TrainConfig() (names are unique across the nested config).
PRESETS: dict[str, dict] = {
    # The paper's model, disturbance, gains, learning rates and reward; what it leaves open is chosen here and
    # documented in the README. The observation adds the tracking errors to the paper's state: with the paper's
    # literal state (preset paper-state) the compensator does not beat the nominal law within this budget.
    # Global-norm gradient clipping at 1 keeps the paper's high actor learning rate from wrecking some seeds.
    # CAPS smoothness terms (temporal and spatial, weight 0.1 each) in the actor loss, chosen on validation by
    # experiments/smoothness.py (README), keep the compensator from chattering between its limits.
    "paper": {"observation": "extended", "gamma": 0.95, "actor_hidden": (64, 64), "critic_hidden": (64, 64),
              "updates_per_step": 2, "episodes": 100, "num_chunks": 20, "max_grad_norm": 1.0, "caps_temporal": 0.1,
              "caps_spatial": 0.1},
    # The same with the paper's literal state {x_d, y_d, psi_d, x, y, psi, u, v, r} as the observation.
    "paper-state": {"gamma": 0.95, "actor_hidden": (64, 64), "critic_hidden": (64, 64), "updates_per_step": 2,
                    "episodes": 100, "num_chunks": 20, "max_grad_norm": 1.0, "caps_temporal": 0.1, "caps_spatial": 0.1},
    # Seconds, for smoke tests.
    "tiny": {"num_envs": 4, "episodes": 2, "horizon": 1.0, "actor_hidden": (16, 16), "critic_hidden": (16, 16),
             "batch_size": 16, "warmup_steps": 5, "num_chunks": 2, "buffer_size": 1000, "eval_rollouts": 4,
             "eval_horizon": 2.0},
}
DEFAULT_PRESET = "paper"


def preset_config(name: str) -> TrainConfig:
    """TrainConfig() with a preset's overrides applied."""
    base = TrainConfig()
    paths = config.field_paths(base)
    return config.apply_updates(base, {paths[k]: v for k, v in PRESETS[name].items()})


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


def parse(argv):
    """Parse flags into (config, options); bad input exits 2 with one line."""
    pre = cli.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default=DEFAULT_PRESET, choices=sorted(PRESETS))
    known, _ = pre.parse_known_args(argv)
    base = preset_config(known.preset)
    parser = cli.ArgumentParser(prog="python -m auvjax.train", description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default=DEFAULT_PRESET, choices=sorted(PRESETS),
                        help=f"starting configuration that the other flags modify [default: {DEFAULT_PRESET}]")
    parser.add_argument("--seed", type=cli.bounded(int, 0, 2**31 - 1),
                        default=0, help="PRNG seed (0 to 2147483647) [default: 0]")
    parser.add_argument("--out", default=None, help="output folder [default: runs/<preset>-<seed>-<time>]")
    parser.add_argument("--resume", default=None, metavar="DIR",
                        help="continue the run in DIR from its last checkpoint (its config and seed are used)")
    parser.add_argument("--save-buffer", action="store_true", help="include the replay buffer in checkpoints "
                        "(needed for a bit-exact resume)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    cli.add_config_flags(parser, base)
    args = parser.parse_args(argv)
    if args.resume:
        given = [k for k, v in vars(args).items() if k.startswith("cfg__") and v is not None]
        if given:
            cli.fail(parser.prog, "argument --resume: config flags cannot be combined with --resume "
                     f"(got {cli.flag_name(given[0].split('__')[-1])})")
        if not (Path(args.resume) / checkpoint.CHECKPOINT).exists():
            cli.fail(parser.prog, f"argument --resume: no {checkpoint.CHECKPOINT} in {args.resume}")
        return checkpoint.load_config(args.resume, TrainConfig()), args
    cfg = cli.config_from_args(base, args)
    try:
        validate_train(cfg)
        validate_sim(cfg.env.sim)
    except (ValueError, cli.UsageError) as err:
        cli.fail(parser.prog, str(err))
    return cfg, args


def run(cfg: TrainConfig, out: Path | str, seed: int, resume: bool = False, save_buffer: bool = False,
        progress: bool = True) -> dict:
    """Train (or continue) in `out`, evaluate L against LRL, write all outputs; returns the evaluation."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    trainer = make_trainer(cfg)
    t_start = time.perf_counter()
    state = jax.jit(trainer.init)(stream_key(seed, "train"), cfg)
    if resume:
        state = checkpoint.restore(out, state)
        meta = json.loads((out / "run.json").read_text())
        save_buffer = meta["save_buffer"]
    else:
        (out / "metrics.jsonl").write_text("")
    (out / "run.json").write_text(json.dumps({"seed": seed, "save_buffer": save_buffer}))
    done = int(state.step) // cfg.chunk_steps
    chunk = jax.jit(trainer.chunk, donate_argnums=0)
    bar = Progress(cfg.num_chunks, done, progress)
    with open(out / "metrics.jsonl", "a") as log:
        for i in range(done, cfg.num_chunks):
            state, metrics = chunk(state, cfg)
            metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
            metrics.update(chunk=i, vector_steps=int(state.step), wall_s=time.perf_counter() - t_start)
            log.write(json.dumps(metrics) + "\n")
            log.flush()
            checkpoint.save(out, state, cfg, include_buffer=save_buffer)
            bar.update(metrics)
    train_s = time.perf_counter() - t_start
    result = compare(cfg.env, cfg.td3, state.agent.actor_params, stream_key(seed, "test"), cfg.eval_rollouts,
                     cfg.eval_horizon, oracle=True)
    result.update(train_seconds=train_s, seed=seed, stream="test")
    (out / "eval.json").write_text(json.dumps(result, indent=2, allow_nan=False))
    write_figures(cfg, state.agent.actor_params, seed, out)
    return result


def write_figures(cfg: TrainConfig, actor_params, seed: int, out: Path) -> None:
    """components.png, errors.png and forces.png of one held-out rollout under L and LRL."""
    from auvjax.plots import plot_errors, plot_forces, plot_trajectory

    tr = traces(cfg.env, cfg.td3, actor_params, stream_key(seed, "test"), cfg.eval_horizon)
    plot_trajectory(None, out / "components.png", "L (nominal) vs LRL (nominal + TD3)", others=tr)
    plot_errors(tr, out / "errors.png", "tracking errors e = eta - eta_d")
    plot_forces(tr["LRL"], out / "forces.png", cfg.env.sim.plant.tau_max, "LRL forces")


def main(argv=None) -> int:
    """CLI entry point."""
    cfg, args = parse(sys.argv[1:] if argv is None else argv)
    if args.resume:
        out = Path(args.resume)
        seed = json.loads((out / "run.json").read_text())["seed"]
    else:
        seed = args.seed
        out = Path(args.out or f"runs/{args.preset}-{seed}-{time.strftime('%Y%m%d-%H%M%S')}")
    print(f"training {cfg.total_steps} vector steps x {cfg.num_envs} envs, {cfg.num_chunks} chunks -> {out}",
          file=sys.stderr)
    result = run(cfg, out, seed, resume=bool(args.resume), save_buffer=args.save_buffer,
                 progress=not args.no_progress)
    rows = {name: result[name] for name in ("L", "LRL", "oracle")}
    print(format_table(rows))
    print(format_control(rows))
    print(format_paired(result["paired"]))
    print(f"test stream of seed {seed}, {cfg.eval_rollouts} rollouts; training {result['train_seconds']:.1f} s; "
          f"wrote {out}/eval.json and figures")
    return 0


def percent(x) -> str:
    """A fraction as a signed percentage with one decimal, 'n/a' for None."""
    return "n/a" if x is None else f"{100 * x:+.1f}%"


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
