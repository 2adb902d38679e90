"""A peer benchmark: auvjax's TD3 against sbx's TD3 (the JAX port of stable-baselines3) on the same problem.

    python experiments/bench_peers.py [--seeds 500,501,502] [--libraries auvjax,sbx] [--episodes N]
                                      [--eval-rollouts 64,256] [--out experiments/results/bench_peers]
                                      [--ttq-json experiments/results/time_to_quality.json | --no-ttq-json]
                                      [--sbx-no-grad-clip] [--sbx-common-clock] [--compile-cache DIR|off]
                                      [--auvjax-set NAME=VALUE ...] [--many N,...]

sbx needs the optional extra `peers`, best in a venv of its own (the CPU torch wheel first, so pip does not pull
a CUDA build):

    python3 -m venv .venv-peers && .venv-peers/bin/python -m pip install torch==2.13.0 \
        && .venv-peers/bin/python -m pip install -e ".[peers]"
    .venv-peers/bin/python experiments/bench_peers.py

Both libraries train on the project's `paper` preset environment (`auvjax.env`, 64 environments), with the same
budget (the preset's episodes x episode steps, in vector steps of all 64 environments) and the hyperparameters read
from `preset_config("paper")` (`sbx_hyperparameters`), and are measured the way `python -m auvjax.bench ttq`
measures auvjax (`bench.time_to_quality`): the budget is split into 20 chunks (5% each); after every chunk L (the
nominal law) and LRL (L plus the library's actor as the compensator, `rollout.make_rollout`) run on the seed's
validation stream (`streams.stream_key(seed, "validation")`) with the clock paused; `reached_s` is the training
wall time (compile included, evaluation excluded) at the first chunk where `bench.beats_paper` holds there, and
the seed's test stream is evaluated once at that chunk (`test_reduction`; after the last chunk when never
reached, as bench ttq does). Unlike bench ttq, training goes on to the full budget and the final policy is then
evaluated on the test stream: the paired per-axis median MSE and the steady reductions, and the control effort a
thruster is asked for (control rate beside the oracle's on the same scenarios, saturation, peak |tau|; issue 12's
measures), so a lower MSE bought with chatter shows as such. The two final policies are also compared with each
other, paired on the same test scenarios: the per-rollout MSE ratio auvjax/sbx, median and quartiles per axis, a
scenario that diverged under either left out (and counted). The evaluation programs are compiled once, ahead of
time, and take the actor parameters as their argument.

A diagnostic: `--auvjax-set NAME=VALUE` (repeatable; the sweep's field names and value syntax, tuples as a/b/c)
trains a third entry, `auvjax-set`, beside the other two on every seed: auvjax with those fields changed, e.g.
every difference below that has a config field set to sbx's side. It is paired against sbx on the same test
scenarios as auvjax is, and listed with its own differences. Only the agent's and the loop's fields may change
(the environment, the budget and the evaluation are the benchmark's); such a run leaves the time-to-quality JSON
alone, since its `peers` are the preset's. A second diagnostic, `--sbx-common-clock`, puts sbx on auvjax's
episode clock: the adapter truncates every environment together at each multiple of the episode length in vector
steps, so a diverged environment, still reset at once, lives only to the common boundary, as auvjax's does with
`reset_diverged` (the JSON's sbx hyperparameters then hold `episode_clock: common`); it too leaves the
time-to-quality JSON alone.

`--many 8,32` is the many-runs mode (experiments/peers/many.py's docstring): N fresh seeds per library, auvjax's
sweep in one program against sbx processes side by side, the trained policies at the paper's quality per hour.

The clock. Before every (library, seed) training JAX's in-memory caches are cleared (`jax.clear_caches`) and by
default the persistent compilation cache is off (`--compile-cache off`), so each seed compiles everything it runs,
as bench ttq's cold run does: auvjax's init and chunk programs (compiled ahead of time, timed, counted once per
seed), sbx's own jitted update and action selection and the adapter's jitted reset and step (compiled lazily
inside `learn`, where each is first called, and counted there). With `--compile-cache DIR` both libraries load
from that cache instead (a warm measurement).

sbx trains on `auvjax.gym.sb3_vec_env` (the project's Gymnasium vector env as a stable-baselines3 `VecEnv`: one
jitted program per vector step of 64 environments, an environment that finishes reset at once with its last
observation in `infos[i]["terminal_observation"]`, the time limit a truncation SB3 bootstraps through, a divergence
a termination). The differences between the two setups are listed in `experiments/peers/setups.py` (and written
into the JSON and the .md); the report's tables are `experiments/peers/report.py`'s.
"""
from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from common import pool  # noqa: E402
from peers.report import VARIANT, _axes, _lost, _quart, markdown, merge_peers, pair_key, peers_block  # noqa: E402
from peers.many import many_counts  # noqa: E402
from peers.report import summary, versions  # noqa: E402
from peers.setups import auvjax_hyperparameters, clipped_adam, difference_rows, differences  # noqa: E402
from peers.setups import sbx_hyperparameters  # noqa: E402

from auvjax import bench, cli, files  # noqa: E402
from auvjax import report as reports  # noqa: E402
from auvjax import env as envlib  # noqa: E402
from auvjax.config import config_to_dict, json_value  # noqa: E402
from auvjax.evaluation import comparison, compensator, eval_sim, oracle_sim  # noqa: E402
from auvjax.metrics import AXES  # noqa: E402
from auvjax.rollout import make_rollout  # noqa: E402
from auvjax.stats import paired  # noqa: E402
from auvjax.streams import stream_key  # noqa: E402
from auvjax.sweep.spec import Fields, parse_grid  # noqa: E402
from auvjax.train import percent, preset_config  # noqa: E402
from auvjax.trainer import ACT_DIM, TrainConfig, compile_trainer, make_trainer  # noqa: E402

PROG = "python experiments/bench_peers.py"
LIBRARIES = ("auvjax", "sbx")
FIXED_BY_BENCH = ("num_envs", "episodes", "num_chunks", "eval_rollouts", "eval_horizon")  # besides every env field
DEFAULT_SEEDS = (500, 501, 502)  # fresh seeds, never used while developing
NUM_CHECKPOINTS = 20  # evaluation checkpoints: the budget in 5% chunks, as bench ttq's paper preset
PRESET = "paper"
DEFAULT_OUT = "experiments/results/bench_peers"
DEFAULT_TTQ_JSON = "experiments/results/time_to_quality.json"
# --- configuration and the hyperparameter mapping -----------------------------------------------------------------

def bench_config(episodes: int | None = None) -> TrainConfig:
    """The `paper` preset with `episodes` (default the preset's) and NUM_CHECKPOINTS chunks."""
    cfg = preset_config(PRESET)
    return cfg.replace(episodes=cfg.episodes if episodes is None else episodes, num_chunks=NUM_CHECKPOINTS)


def auvjax_overrides(items, cfg: TrainConfig) -> dict:
    """`--auvjax-set NAME=VALUE` items as {field: value}, each a field of the agent or the loop that the benchmark
    does not fix; cli.UsageError naming the flag otherwise."""
    fields, out = Fields(cfg), {}
    for text in items:
        name, values = parse_grid(text, fields, "--auvjax-set")
        if len(values) != 1:
            raise cli.UsageError(f"argument --auvjax-set: {name}: expected one value, got {len(values)}")
        if fields.paths[name][0] == "env" or name in FIXED_BY_BENCH:
            raise cli.UsageError(f"argument --auvjax-set: {name} is fixed by the benchmark (every library trains "
                                 f"on the same environment and budget and is evaluated alike)")
        if name in out:
            raise cli.UsageError(f"argument --auvjax-set: {name} given twice")
        out[name] = values[0]
    return out


def library_configs(cfg: TrainConfig, overrides: dict) -> dict[str, TrainConfig]:
    """Each library's config: `cfg` for auvjax and sbx, and with `overrides` set for the VARIANT when any."""
    cfgs = {lib: cfg for lib in LIBRARIES}
    if overrides:
        cfgs[VARIANT] = Fields(cfg).apply(cfg, overrides)
    return cfgs


def is_auvjax(lib: str) -> bool:
    """Whether `lib` is trained by auvjax's own trainer (the preset's or the VARIANT)."""
    return lib in ("auvjax", VARIANT)


# --- the two libraries, chunk by chunk -----------------------------------------------------------------------------

def sbx_actor(cfg: TrainConfig):
    """sbx's TD3 actor module for `cfg`'s actor widths."""
    from sbx.td3.policies import Actor

    return Actor(net_arch=list(cfg.td3.actor_hidden), action_dim=ACT_DIM)


def sbx_policy(actor):
    """`(params, obs) -> action` of sbx's actor for one observation (the actor wants a batch axis)."""
    return lambda params, obs: actor.apply(params, obs[None])[0]


def example_params(lib: str, cfg: TrainConfig):
    """Actor parameters of the right structure for `lib` (to compile its evaluation before training)."""
    obs = jnp.zeros((1, envlib.obs_dim(cfg.env)))
    if is_auvjax(lib):
        from auvjax.td3 import td3_init

        return td3_init(jax.random.key(0), cfg.td3, obs.shape[1], ACT_DIM).actor_params
    return sbx_actor(cfg).init(jax.random.PRNGKey(0), obs)


class Evaluator:
    """The held-out programs, compiled once ahead of time: L, the oracle (the floor of the control rate, test
    only), and LRL of every library (its config in `cfgs`; one environment for all) with its actor parameters as
    the argument, on `n_validation` and `n_test` scenarios of a stream."""

    def __init__(self, cfgs: dict[str, TrainConfig], libraries, n_validation: int, n_test: int):
        cfg = cfgs["auvjax"]
        sim = eval_sim(cfg.env, cfg.eval_horizon)
        key = stream_key(0, "validation")
        self.counts = {"validation": n_validation, "test": n_test}
        self.programs = {("test", "oracle"): make_rollout(oracle_sim(sim), n_test).lower(key).compile()}
        for stream, n in self.counts.items():
            self.programs[stream, "L"] = make_rollout(sim, n).lower(key).compile()
            for lib in libraries:
                c = cfgs[lib]
                comp = compensator(c.env, c.td3, policy=None if is_auvjax(lib) else sbx_policy(sbx_actor(c)))
                run = make_rollout(sim, n, compensator=comp, action_scale=c.env.action_scale)
                self.programs[stream, lib] = run.lower(key, example_params(lib, c)).compile()

    def base(self, seed: int, stream: str, controller: str = "L") -> tuple:
        """(per_rollout, diverged) of L (or the oracle, on test) on the seed's stream, on the host."""
        return jax.device_get(self.programs[stream, controller](stream_key(seed, stream))[:2])

    def learned(self, lib: str, seed: int, stream: str, params) -> tuple:
        """(per_rollout, diverged) of LRL with `lib`'s actor `params` on the seed's stream, on the host."""
        return jax.device_get(self.programs[stream, lib](stream_key(seed, stream), params)[:2])


class AuvjaxRun:
    """auvjax's own trainer (`make_trainer`), one chunk at a time; init and chunk are compiled when it is built, as
    the train CLI compiles them (`compile_trainer`: side by side, and from the executable cache when it is on)."""

    def __init__(self, cfg: TrainConfig, seed: int, **_):
        self.cfg, self.key = cfg, stream_key(seed, "train")
        trainer = make_trainer(cfg)
        t = time.perf_counter()
        self._init, self._chunk, _ = compile_trainer(trainer, self.key, cfg)
        self.compile_s = time.perf_counter() - t
        self.state, self.sums = None, {"diverged": 0.0, "updates": 0.0, "skipped_updates": 0.0}

    def start(self) -> None:
        """Initialise agent, buffer and environments."""
        self.state = jax.block_until_ready(self._init(self.key, self.cfg))

    def chunk(self) -> None:
        """Train one chunk."""
        self.state, metrics = self._chunk(self.state, self.cfg)
        jax.block_until_ready(self.state)
        for name in self.sums:
            self.sums[name] += float(metrics[name])

    def actor_params(self):
        """The current actor parameters."""
        return self.state.agent.actor_params

    def vector_steps(self) -> int:
        """Vector steps trained so far."""
        return int(self.state.step)

    def training(self) -> dict:
        """Counts over the training so far (divergences, updates, skipped non-finite updates)."""
        return {"diverged_episodes": int(self.sums["diverged"]), "updates": int(self.sums["updates"]),
                "skipped_updates": int(self.sums["skipped_updates"])}


class SbxRun:
    """sbx's TD3 on the adapter, one chunk (`learn` of chunk_timesteps transitions) at a time."""

    def __init__(self, cfg: TrainConfig, seed: int, grad_clip: bool = True, common_clock: bool = False):
        from sbx import TD3
        from stable_baselines3.common.noise import NormalActionNoise

        from auvjax.gym import sb3_vec_env

        self.hp = sbx_hyperparameters(cfg, grad_clip, common_clock)
        # TD3(seed=seed) seeds the VecEnv, whose first reset then draws from the seed's train stream
        self.venv = sb3_vec_env(num_envs=cfg.num_envs, config=cfg.env, common_clock=common_clock)
        policy_kwargs = dict(self.hp["policy_kwargs"])
        if self.hp["grad_clip_global_norm"] is not None:
            policy_kwargs["optimizer_class"] = clipped_adam(self.hp["grad_clip_global_norm"])
        noise = self.hp["action_noise"]
        kwargs = dict(self.hp["td3_kwargs"], train_freq=tuple(self.hp["td3_kwargs"]["train_freq"]))
        self.model = TD3("MlpPolicy", self.venv, policy_kwargs=policy_kwargs, seed=seed, verbose=0,
                         action_noise=NormalActionNoise(np.asarray(noise["mean"], np.float32),
                                                        np.asarray(noise["sigma"], np.float32)), **kwargs)
        self.compile_s, self._first = None, True

    def start(self) -> None:
        """Nothing beyond construction (the first `learn` resets the environments)."""

    def chunk(self) -> None:
        """Train one chunk: `learn` continues the run (no reset, same step counter)."""
        self.model.learn(total_timesteps=self.hp["chunk_timesteps"], reset_num_timesteps=self._first,
                         log_interval=None)
        self._first = False
        jax.block_until_ready(self.model.policy.actor_state.params)

    def actor_params(self):
        """The current actor parameters."""
        return self.model.policy.actor_state.params

    def vector_steps(self) -> int:
        """Vector steps trained so far."""
        return int(self.model.num_timesteps) // self.venv.num_envs

    def training(self) -> dict:
        """Counts over the training so far (the adapter's terminations, truncations and sanitized transitions,
        sbx's gradient steps)."""
        c = self.venv.counts
        return {"diverged_episodes": c["terminated"], "truncated_episodes": c["truncated"],
                "sanitized_transitions": c["sanitized_transitions"], "updates": int(self.model._n_updates)}


RUNS = {"auvjax": AuvjaxRun, "sbx": SbxRun, VARIANT: AuvjaxRun}


# --- one (library, seed): train, validate per chunk, test at the stop and at the end ------------------------------

def control_effort(summary: dict) -> dict:
    """A controller's control rate, saturation fraction and peak |tau| per axis, means over its non-diverged
    rollouts (`stats.summarize`)."""
    return {k: summary[k] for k in ("control_rate", "saturation_fraction", "peak_tau")}


def _compact(result: dict) -> dict:
    """The steady reductions, paired median MSE, outcomes and control effort of a `comparison` result."""
    pair = result["paired"]
    return {"control": {c: control_effort(result[c]) for c in ("L", "LRL", "oracle") if c in result},
            "reduction_of_means": pair["steady"]["reduction_of_means"],
            "reduction_median": pair["steady"]["reduction_median"],
            "whole_horizon": {"reduction_of_means": pair["reduction_of_means"],
                              "reduction_median": pair["reduction_median"]},
            "paired_median_mse": {c: {"mse": pair[c]["mse_median"], "mse_steady": pair[c]["mse_steady_median"]}
                                  for c in ("L", "LRL")},
            "paired": {"n": pair["n"], "excluded": pair["excluded"]},
            "outcomes": {c: result[c]["outcomes"] for c in ("L", "LRL")}}


def train_seed(lib: str, cfg: TrainConfig, seed: int, evaluator: Evaluator, base: dict, grad_clip: bool = True,
               log=print, common_clock: bool = False) -> tuple[dict, tuple]:
    """Train `lib` on `seed` to the full budget, validating after every chunk (sbx with `grad_clip` and
    `common_clock`); returns (its row, the final policy's test (per_rollout, diverged))."""
    jax.clear_caches()  # every (library, seed) compiles its own programs; the evaluator's are compiled already
    t = time.perf_counter()
    run = RUNS[lib](cfg, seed, grad_clip=grad_clip, common_clock=common_clock)
    run.start()
    train_s, eval_s = time.perf_counter() - t, 0.0
    history, reached = [], None
    for i in range(NUM_CHECKPOINTS):
        t = time.perf_counter()
        run.chunk()
        train_s += time.perf_counter() - t
        t = time.perf_counter()
        params = run.actor_params()
        val = comparison(base["validation"], evaluator.learned(lib, seed, "validation", params))
        passed = bench.beats_paper(val["paired"], val["L"], val["LRL"])
        steps = run.vector_steps()
        history.append({"chunk": i, "vector_steps": steps, "train_s": train_s,
                        "reduction_of_means": val["paired"]["steady"]["reduction_of_means"],
                        "outcomes": {c: val[c]["outcomes"] for c in ("L", "LRL")}, "passed": passed})
        if passed and reached is None:
            test = _compact(comparison(base["test"], evaluator.learned(lib, seed, "test", params)))
            reached = {"reached_s": train_s, "chunk": i, "vector_steps": steps, "test": test}
        eval_s += time.perf_counter() - t
        red = val["paired"]["steady"]["reduction_of_means"]
        log(f"  {lib} seed {seed} chunk {i + 1}/{NUM_CHECKPOINTS}: {steps} vector steps, train {train_s:.1f} s; "
            f"validation steady reduction of means " + "  ".join(f"{a} {percent(red[a])}" for a in AXES)
            + f"; passed {'yes' if passed else 'no'}"
            + (f" (first at chunk {reached['chunk'] + 1})" if reached else ""))
    t = time.perf_counter()
    final_run = evaluator.learned(lib, seed, "test", run.actor_params())
    final = _compact(comparison(base["test"], final_run, base["oracle"]))
    eval_s += time.perf_counter() - t
    at = reached["test"] if reached else final
    row = {"seed": seed, "reached_s": reached["reached_s"] if reached else None,
           "reached_chunk": reached["chunk"] if reached else None,
           "reached_vector_steps": reached["vector_steps"] if reached else None,
           "test_at": "reached" if reached else "final (never reached)",
           "test_reduction": at["reduction_of_means"], "test_reduction_median": at["reduction_median"],
           "test_outcomes": at["outcomes"], "train_s": train_s, "compile_s": run.compile_s, "eval_s": eval_s,
           "final": {"vector_steps": run.vector_steps(), **final}, "training": run.training(),
           "validation_history": history}
    return row, final_run


# --- auvjax against sbx, paired on the same test scenarios ---------------------------------------------------------

def pair_libraries(auvjax_run: tuple, sbx_run: tuple) -> dict:
    """Per-rollout MSE ratio auvjax/sbx of two final policies on the same scenarios (either diverged: left out)."""
    div_a, div_s = np.asarray(auvjax_run[1], bool), np.asarray(sbx_run[1], bool)
    block = paired({"sbx": sbx_run, "auvjax": auvjax_run}, base="sbx")
    vs = block["vs_base"]["auvjax"]
    return {"n": block["n"], "excluded": block["excluded"],
            "excluded_by": {"auvjax_only": int((div_a & ~div_s).sum()), "sbx_only": int((div_s & ~div_a).sum()),
                            "both": int((div_a & div_s).sum())},
            "ratio": vs["ratio"], "steady_ratio": vs["steady"]["ratio"],
            "reduction_median": vs["reduction_median"], "steady_reduction_median": vs["steady"]["reduction_median"],
            "median_mse": {lib: {"mse": block["summaries"][lib]["mse_median"],
                                 "mse_steady": block["summaries"][lib]["mse_steady_median"]}
                           for lib in ("auvjax", "sbx")}}


# --- the time-to-quality JSON ------------------------------------------------------------------------------------

def read_ttq_json(path: Path) -> dict | None:
    """The time-to-quality JSON at `path` (None when there is none); one line naming --ttq-json when unusable."""
    if not path.exists():
        return None
    try:
        data = files.read_json(path)
    except files.FileFormatError as err:
        cli.fail(PROG, f"argument --ttq-json: {err}")
    if not isinstance(data, dict):
        cli.fail(PROG, f"argument --ttq-json: {path} does not hold a JSON object")
    return data


# --- the report --------------------------------------------------------------------------------------------------

# --- command line ------------------------------------------------------------------------------------------------

def _seeds(text: str) -> list[int]:
    seeds = [cli.bounded(int, 0, 2**31 - 1)(p.strip()) for p in text.split(",") if p.strip()]
    if not seeds or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"expected distinct comma-separated seeds 0 to 2147483647, got {text!r}")
    return seeds


def _libraries(text: str) -> list[str]:
    libs = [p.strip() for p in text.split(",") if p.strip()]
    if not libs or len(set(libs)) != len(libs) or any(lib not in LIBRARIES for lib in libs):
        raise argparse.ArgumentTypeError(f"expected distinct comma-separated names from {','.join(LIBRARIES)}, "
                                         f"got {text!r}")
    return libs


def _rollouts(text: str) -> tuple[int, int]:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected VALIDATION,TEST (two integers 1 to 1048576), got {text!r}")
    return tuple(cli.bounded(int, 1, 1 << 20)(p) for p in parts)


def parse(argv) -> argparse.Namespace:
    """Command-line options (bad input: one line naming the flag, exit 2)."""
    cfg = preset_config(PRESET)
    n_val, n_test = bench.ttq_rollouts(argparse.Namespace(validation_rollouts=None, test_rollouts=None, quick=False))
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=_seeds, default=list(DEFAULT_SEEDS), metavar="S,S,...",
                   help=f"seeds, each with its own train, validation and test streams "
                        f"[default: {','.join(map(str, DEFAULT_SEEDS))}]")
    p.add_argument("--libraries", type=_libraries, default=list(LIBRARIES), metavar="NAME,...",
                   help=f"which libraries to train, from {','.join(LIBRARIES)} [default: {','.join(LIBRARIES)}]")
    p.add_argument("--episodes", type=cli.bounded(int, 1, 10**7), default=None,
                   help=f"training episodes of {cfg.env.episode_steps} vector steps (a smaller value for a smoke "
                        f"run) [default: the preset's, {cfg.episodes}]")
    p.add_argument("--eval-rollouts", type=_rollouts, default=(n_val, n_test), metavar="VALIDATION,TEST",
                   help=f"validation and test scenarios per seed [default: {n_val},{n_test}, as bench ttq]")
    p.add_argument("--out", default=DEFAULT_OUT,
                   help=f"output path without suffix: writes OUT.json and OUT.md [default: {DEFAULT_OUT}]")
    p.add_argument("--ttq-json", default=DEFAULT_TTQ_JSON, metavar="PATH",
                   help=f"if this time-to-quality JSON exists, add or replace its top-level `peers` object "
                        f"[default: {DEFAULT_TTQ_JSON}]")
    p.add_argument("--no-ttq-json", action="store_true", help="leave the time-to-quality JSON alone")
    p.add_argument("--sbx-no-grad-clip", action="store_true",
                   help="stock Adam for sbx (no global-norm gradient clip through its optimizer_class)")
    p.add_argument("--sbx-common-clock", action="store_true",
                   help="a diagnostic: sbx's environments all truncated together at every episode boundary, as "
                        "auvjax's with reset_diverged (a diverged one still reset at once); leaves the "
                        "time-to-quality JSON alone")
    p.add_argument("--compile-cache", default="off", metavar="DIR|off",
                   help="persistent XLA compilation cache for both libraries; 'off' makes every seed compile "
                        "everything it runs, as bench ttq's cold run [default: off]")
    p.add_argument("--many", type=many_counts, default=None, metavar="N,...",
                   help="many-runs mode (experiments/peers/many.py): N fresh seeds per library, the sweep against "
                        "sbx processes side by side; policies per hour")
    p.add_argument("--auvjax-set", action="append", default=[], metavar="NAME=VALUE",
                   help=f"(repeatable) also train `{VARIANT}`: auvjax with this agent or loop field changed (the "
                        f"sweep's names; tuples as a/b/c), paired against sbx as auvjax is; leaves the "
                        f"time-to-quality JSON alone")
    args = p.parse_args(argv)
    args.cfg = bench_config(args.episodes)
    if args.cfg.total_steps % NUM_CHECKPOINTS:
        p.error(f"argument --episodes: {args.cfg.total_steps} vector steps do not split into {NUM_CHECKPOINTS} "
                f"equal chunks")
    try:
        args.overrides = auvjax_overrides(args.auvjax_set, args.cfg)
        args.cfgs = library_configs(args.cfg, args.overrides)
        if args.many and (args.overrides or args.sbx_common_clock):
            raise cli.UsageError("argument --many: not with --auvjax-set or --sbx-common-clock")
    except ValueError as err:  # cli.UsageError among them, and a config that does not validate
        p.error(str(err))
    return args


def output_paths(out: str, prog: str = PROG) -> tuple[Path, Path]:
    """OUT.json and OUT.md for `--out` (a trailing .json or .md is dropped), checked writable before any work; errors
    name `prog`."""
    text = str(out)
    stem = Path(text[:-len(Path(text).suffix)]) if Path(text).suffix in (".json", ".md") else Path(text)
    if not text.strip() or not stem.name:
        cli.fail(prog, f"argument --out: expected a path, got {text!r}")
    return (cli.output_file(prog, "--out", stem.parent / f"{stem.name}.json"),
            cli.output_file(prog, "--out", stem.parent / f"{stem.name}.md"))


def check_sbx(libraries) -> None:
    """One line naming --libraries when sbx is asked for but the `peers` extra is not installed."""
    if "sbx" not in libraries:
        return
    try:
        import gymnasium  # noqa: F401
        import sbx  # noqa: F401
        import stable_baselines3  # noqa: F401
    except ImportError as err:
        cli.fail(PROG, f"argument --libraries: sbx needs the optional extra `peers` (pip install -e \".[peers]\", "
                       f"see this script's docstring): {err}")


def main(argv=None) -> int:
    """Check the outputs, train every library on every seed, evaluate, and write the JSON, the .md and `peers`."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse(argv)
    json_path, md_path = output_paths(args.out)
    ttq_path, ttq = None, None
    if not args.no_ttq_json and not args.overrides and not args.sbx_common_clock:
        ttq_path = Path(args.ttq_json) if str(args.ttq_json).strip() else None
        if ttq_path is None:
            cli.fail(PROG, "argument --ttq-json: expected a path, got ''")
        ttq = read_ttq_json(ttq_path)
        if ttq is not None:
            cli.output_file(PROG, "--ttq-json", ttq_path)
    check_sbx(args.libraries)
    if args.many:
        from peers import many

        return many.run(sys.modules[__name__], args, ttq_path, shlex.join(["python", PROG.split()[1], *argv]))
    cache = cli.use_compile_cache(args.compile_cache, PROG)
    cfg, cfgs, seeds = args.cfg, args.cfgs, args.seeds
    libs = list(args.libraries)
    if args.overrides:  # trained right after auvjax (or first), so each seed's auvjax runs sit side by side
        libs.insert(libs.index("auvjax") + 1 if "auvjax" in libs else 0, VARIANT)
    n_val, n_test = args.eval_rollouts
    command = shlex.join(["python", "experiments/bench_peers.py", *argv])
    load_at_start = bench.load_average()
    t_all = time.perf_counter()
    print(f"peer benchmark: {', '.join(libs)} on preset {PRESET}, seeds {seeds}; {cfg.num_envs} envs x "
          f"{cfg.total_steps} vector steps in {NUM_CHECKPOINTS} chunks; {n_val} validation / {n_test} test rollouts; "
          f"compilation cache {cache or 'off'}; {jax.default_backend()}, load average {load_at_start}", flush=True)
    t = time.perf_counter()
    evaluator = Evaluator(cfgs, libs, n_val, n_test)
    print(f"compiled the evaluation programs in {time.perf_counter() - t:.1f} s", flush=True)

    rows: dict[str, list] = {lib: [] for lib in libs}
    finals: dict[str, list] = {lib: [] for lib in libs}
    for seed in seeds:
        base = {stream: evaluator.base(seed, stream) for stream in ("validation", "test")}
        base["oracle"] = evaluator.base(seed, "test", "oracle")
        for lib in libs:
            row, final_run = train_seed(lib, cfgs[lib], seed, evaluator, base, grad_clip=not args.sbx_no_grad_clip,
                                        common_clock=args.sbx_common_clock)
            rows[lib].append(row)
            finals[lib].append(final_run)
            when = "not reached" if row["reached_s"] is None else \
                f"reached in {row['reached_s']:.1f} s at {row['reached_vector_steps']} vector steps"
            print(f"{lib} seed {seed}: {when}; test reduction ({row['test_at']}) {_axes(row['test_reduction'])}; "
                  f"full budget {row['train_s']:.1f} s, final test steady reduction of means "
                  f"{_axes(row['final']['reduction_of_means'])}, median {_axes(row['final']['reduction_median'])}; "
                  f"outcomes L {_lost(row['final']['outcomes']['L'])}, LRL {_lost(row['final']['outcomes']['LRL'])}",
                  flush=True)

    grad_clip = not args.sbx_no_grad_clip
    report = {
        "benchmark": "bench_peers", "command": command, "environment": bench.environment(load_at_start),
        "versions": versions(), "preset": PRESET, "seeds": seeds, "libraries_run": libs,
        "budget": {"num_envs": cfg.num_envs, "episodes": cfg.episodes, "episode_steps": cfg.env.episode_steps,
                   "total_vector_steps": cfg.total_steps, "transitions": cfg.total_steps * cfg.num_envs,
                   "checkpoints": NUM_CHECKPOINTS, "chunk_vector_steps": cfg.chunk_steps},
        "eval_rollouts": {"validation": n_val, "test": n_test}, "eval_horizon_s": cfg.eval_horizon,
        "steady_t0_s": cfg.env.sim.steady_t0, "criterion": bench.CRITERION, "paper_reduction": bench.PAPER_REDUCTION,
        "clock": "train_s / reached_s: wall seconds of building the run (auvjax: compiling init and chunk; sbx: the "
                 "model, whose programs compile inside its first learn call) and of the chunks, evaluation "
                 "excluded (eval_s); JAX's caches cleared before every library and seed; compilation cache "
                 f"{cache or 'off'}",
        "compile_cache": None if cache is None else str(cache),
        "hyperparameters": {"auvjax": auvjax_hyperparameters(cfg),
                            "sbx": sbx_hyperparameters(cfg, grad_clip, args.sbx_common_clock)},
        "config": config_to_dict(cfg),
        "differences": difference_rows(cfg, args.sbx_common_clock),
        "libraries": {lib: {"per_seed": rows[lib], "summary": summary(rows[lib])} for lib in libs},
        "outputs": {"json": str(json_path), "md": str(md_path)},
    }
    if args.overrides:
        v = cfgs[VARIANT]
        report["hyperparameters"][VARIANT] = auvjax_hyperparameters(v)
        report["auvjax_set"] = {"fields": {k: json_value(x) for k, x in args.overrides.items()},
                                "config": config_to_dict(v),
                                "differences": difference_rows(v, args.sbx_common_clock)}
    for lib in ("auvjax", VARIANT):
        if lib in libs and "sbx" in libs:
            per_seed = [{"seed": s, **pair_libraries(a, b)} for s, a, b in zip(seeds, finals[lib], finals["sbx"])]
            report[pair_key(lib)] = {
                "per_seed": per_seed, "pooled": pair_libraries(pool(finals[lib]), pool(finals["sbx"])),
                "note": f"final policies on each seed's test stream; ratio = {lib} / sbx per rollout (MSE whole "
                        "horizon, steady_ratio the steady window); scenarios diverged under either left out"}
    report["wall_s"] = time.perf_counter() - t_all
    report = files.finite_json(report)
    with cli.writing(PROG, "--out", json_path):
        report = reports.write(json_path, report, markdown)
    print(f"wrote {json_path} and {md_path}")
    for lib in ("auvjax", VARIANT):
        if pair_key(lib) in report:
            p = report[pair_key(lib)]["pooled"]
            print(f"{lib} / sbx per-rollout MSE ratio, pooled over seeds ({p['n']} scenarios kept, {p['excluded']} "
                  f"left out): " + "  ".join(f"{a} {_quart(p['ratio'], a)}" for a in AXES))
    for topic, left, right in differences(cfg, args.sbx_common_clock):
        print(f"difference, {topic}: auvjax {left}; sbx {right}")
    peers = peers_block(report)
    if (args.overrides or args.sbx_common_clock) and not args.no_ttq_json:
        print(f"--auvjax-set or --sbx-common-clock given: {args.ttq_json} left alone (its peers are the preset's)")
    if ttq_path is not None and not peers:
        print(f"no peer library ran: {ttq_path} left alone")
    if ttq_path is not None and peers:
        ttq = read_ttq_json(ttq_path)  # again: keep whatever else changed in it during the run
        if ttq is None:
            print(f"{ttq_path} does not exist: no `peers` written")
        else:
            with cli.writing(PROG, "--ttq-json", ttq_path):
                reports.write(ttq_path, merge_peers(ttq, peers))
            print(f"replaced `peers` ({', '.join(peers)}) in {ttq_path}")
    print(f"done in {report['wall_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
