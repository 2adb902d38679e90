"""Hyperparameter sweeps as one jitted, vmapped, sharded program: `python -m auvjax.sweep [flags]`.

A sweep trains a population of members: every point of a grid (`--grid NAME=V1,V2,...`, repeatable; the grid is
the Cartesian product) combined with every random sample (`--random NAME=DIST:LOW:HIGH`, `--num-samples N`, drawn
reproducibly from `--sample-seed`), each with `--seeds` training seeds. Swept names are config field names (as in
`python -m auvjax.train --help`, e.g. actor_lr, critic_lr, expl_noise, policy_noise, xi, gamma, q_weight,
r_weight, eps_mass, eps_damp, sin_amp); every train config flag (`--episodes 40`, ...) and `--preset` set the base
every member starts from. Example:

    python -m auvjax.sweep --preset tiny --grid actor_lr=1e-3,5e-3 --grid gamma=0.9,0.95 --seeds 3
    python -m auvjax.sweep --preset paper --random critic_lr=loguniform:1e-4:1e-2 --num-samples 8 --seeds 2
    python -m auvjax.sweep --spec sweep.json

Values: tuple fields take `a/b/c` (or one value for all axes), e.g. `--grid q_weight=1,2/2/1`. Distributions:
`uniform:LOW:HIGH`, `loguniform:LOW:HIGH` (LOW > 0), `choice:V1:V2:...`; for tuple fields one variate moves all
components together between LOW and HIGH (e.g. `sin_amp=uniform:50/150/5:200/600/20`).

Traced versus static fields. Members differing only in traced fields (learning rates live in the optimiser
state, so they are traced too) run as ONE program: their configs are stacked leaf by leaf and
`jax.vmap(trainer.chunk)` trains them together, one jitted call per chunk (one progress bar for the sweep,
per-member metrics appended to curves.jsonl). Static fields (network sizes, batch_size, num_envs, buffer_size,
observation, ...) shape the program: `--grid` and `--random` refuse them; `--static-grid NAME=V1,V2` sweeps them as
an outer Python loop over a few compiled programs. `--members-per-program K` splits a large population into
programs of at most K members (they reuse one compilation).

The spec file (`--spec FILE`, JSON) holds the same things; flags given on the command line win:

    {"preset": "tiny", "base": {"episodes": 4}, "grid": {"actor_lr": [1e-3, 5e-3], "q_weight": [[1, 1, 1], 2]},
     "random": {"critic_lr": "loguniform:1e-4:1e-2"}, "num_samples": 4, "static_grid": {"batch_size": [16, 32]},
     "seeds": 2, "seed": 0, "sample_seed": 0, "members_per_program": 64, "select": "mse"}

Devices. The population axis is sharded over every visible device (`auvjax.sharding`: a 1-D Mesh named `pop`,
`jax.shard_map` with PartitionSpec('pop')), padded to a multiple of the device count (padding members are copies
that never reach the outputs). One CPU, several GPUs, or `XLA_FLAGS=--xla_force_host_platform_device_count=4` on a
CPU all run the same command. Several hosts: start the same command on every host with `--distributed`, which
calls `jax.distributed.initialize()` before jax touches a device; the coordinator comes from
`--coordinator-address HOST:PORT --num-processes N --process-id I` (or JAX_COORDINATOR_ADDRESS), or is detected on
SLURM / Open MPI / TPU pods, e.g.

    srun -N 4 python -m auvjax.sweep --distributed --preset paper --grid actor_lr=1e-3,5e-3 --seeds 8
    # or by hand, on host i of N:
    python -m auvjax.sweep --distributed --coordinator-address host0:1234 --num-processes N --process-id i ...

Every host builds the same member list; process 0 writes the outputs. A one-member sweep is not split over the
environment batch (it runs one padded copy per device). Sharded and unsharded runs agree to ~1e-6 (relative),
not bit for bit: XLA compiles the per-device block of members with different fusion and vectorisation than the
whole batch, and the same holds for a vmapped member against that member trained alone.

Memory. Before allocating, the population's replay buffers (buffer_size * (2 obs_dim + act_dim + 2) * 4 bytes per
member) and the rest of its train state (from `jax.eval_shape` of init) are compared with the memory available
(host memory on CPU, `memory_stats()['bytes_limit']` less bytes in use per accelerator; `--max-memory-gb`
overrides it); a population that does not fit is refused with exit 2 and a suggestion. The estimate is the state
kept between chunks (each chunk donates its input state); XLA's temporaries within a chunk come on top.

Evaluation: three disjoint key streams per seed (`auvjax.streams`). Training draws come from the seed's train
stream. Every member is evaluated on its seed's VALIDATION stream (`evaluation.compare`'s layout: the member's
config, eval_rollouts rollouts of eval_horizon seconds, L and LRL on the same scenarios, here vmapped over the
population); only those numbers choose. The best member: the setting (hyperparameter point) with the fewest extra
diverged validation rollouts (LRL beyond L), then the highest mean over its seeds of the score, the mean over x,
y, psi of the paired median MSE reduction (1 - median of the per-scenario ratios LRL/L over the scenarios neither
diverged on; whole horizon with `--select mse`, steady window with `steady`); its best seed. That winner alone is
then re-evaluated with `evaluation.compare` on its seed's TEST stream, never looked at before: the reported
numbers.

Outputs (`--out DIR`): members.csv and members.json (one row per member, validation numbers, `eval_stream`:
swept values, seed, score, per-axis MSE and steady MSE of L and LRL, their outcome counts (`L_tracked`,
`L_heading_lost`, `L_diverged`, `LRL_...`), control rates (`L_control_rate_*`, `LRL_control_rate_*`) and
the compensator's saturation fraction (`LRL_saturation_*`), the unpaired reductions of the means (`red_mse_*`,
`red_steady_*`), the paired count `paired_n` and median reductions (`red_median_*`, `red_median_steady_*`),
last-chunk training reward, training divergences, and train_seconds_per_member = its program's wall time,
compilation included, over its members; members.json adds the full evaluation under `eval`), curves.jsonl (per
chunk, per member),
actors.msgpack (every member's final actor parameters), best_config.json and an identical config.json (so
`checkpoint.load_config(DIR, TrainConfig())` rebuilds the best member's config), best/ (config.json, the best
member's final state as checkpoint.msgpack without the replay buffer, eval.json: its TEST stream evaluation;
`checkpoint.load_policy(DIR/best)` works), reduction.png (validation paired median reduction against each swept
hyperparameter) and sweep.json (the resolved sweep, with `select_stream` and `report_stream`).
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import difflib
import itertools
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import checkpoint, cli, config, sharding
from auvjax.evaluation import compare, comparison, eval_sim, learned_rollout
from auvjax.metrics import AXES
from auvjax.outcomes import OUTCOMES
from auvjax.rollout import make_rollout
from auvjax.rollout import validate as validate_sim
from auvjax.streams import stream_key
from auvjax.train import DEFAULT_PRESET, PRESETS, Progress, format_paired, preset_config
from auvjax.trainer import ACT_DIM, TrainConfig, make_trainer
from auvjax.trainer import validate as validate_train

PROG = "python -m auvjax.sweep"
DISTRIBUTIONS = ("uniform", "loguniform", "choice")
SELECT = ("mse", "steady")
SPEC_KEYS = ("preset", "base", "grid", "random", "num_samples", "static_grid", "seeds", "seed", "sample_seed",
             "members_per_program", "select")
CONTROLLERS = ("L", "LRL")
# Every member is scored on the first stream (it chooses); only the winner is evaluated on the second (reported).
SELECT_STREAM, REPORT_STREAM = "validation", "test"
REDUCTIONS = ("mse", "steady", "median", "median_steady")  # the red_{kind}_{axis} columns, averaged per setting


# --- the sweep description ---------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Distribution:
    """A random-search distribution: uniform / loguniform between low and high, or a choice among values."""

    kind: str
    low: Any = None
    high: Any = None
    values: tuple = ()


@dataclasses.dataclass
class SweepSpec:
    """What to sweep: the base config's preset, grids, random distributions, static grids and seeds."""

    preset: str = DEFAULT_PRESET
    base: dict = dataclasses.field(default_factory=dict)
    grid: dict = dataclasses.field(default_factory=dict)
    random: dict = dataclasses.field(default_factory=dict)
    num_samples: int = 1
    static_grid: dict = dataclasses.field(default_factory=dict)
    seeds: tuple = (0,)
    sample_seed: int = 0
    members_per_program: int | None = None
    select: str = "mse"

    def to_dict(self) -> dict:
        """JSON-able form (distributions as 'kind:low:high' text)."""
        def dist(d: Distribution):
            if d.kind == "choice":
                return "choice:" + ":".join(format_value(v) for v in d.values)
            return f"{d.kind}:{format_value(d.low)}:{format_value(d.high)}"
        return {"preset": self.preset, "base": {k: _jsonable(v) for k, v in self.base.items()},
                "grid": {k: [_jsonable(v) for v in vs] for k, vs in self.grid.items()},
                "random": {k: dist(d) for k, d in self.random.items()}, "num_samples": self.num_samples,
                "static_grid": {k: [_jsonable(v) for v in vs] for k, vs in self.static_grid.items()},
                "seeds": list(self.seeds), "sample_seed": self.sample_seed,
                "members_per_program": self.members_per_program, "select": self.select}


@dataclasses.dataclass
class Member:
    """One member of the population: its swept values, seed and full config."""

    index: int
    setting: int  # the hyperparameter point (members differing only in seed share it)
    group: int  # the static point (members of one group share a compiled program)
    seed: int
    values: dict
    cfg: TrainConfig


def _jsonable(v):
    return list(v) if isinstance(v, tuple) else v


def format_value(v) -> str:
    """A value as flag text: tuples joined by '/', floats in short form."""
    if isinstance(v, tuple):
        return "/".join(format_value(x) for x in v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


class Fields:
    """The config's leaf fields by name: path, dataclass field, default, static or not."""

    def __init__(self, base: TrainConfig):
        self.base = base
        self.paths = config.field_paths(base)
        self.info = {path[-1]: (path, f, default) for path, f, default in config.config_fields(base)}

    def name(self, raw: str, flag: str) -> str:
        """Validate a field name (hyphens allowed); unknown names raise UsageError with a suggestion."""
        name = raw.strip().replace("-", "_")
        if name not in self.paths:
            close = difflib.get_close_matches(name, list(self.paths), n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise cli.UsageError(f"argument {flag}: unknown config field {raw.strip()!r}{hint}")
        return name

    def is_static(self, name: str) -> bool:
        """Whether the field shapes the compiled program."""
        return not self.info[name][1].metadata.get("pytree_node", True)

    def parse(self, name: str, text: str, flag: str):
        """One value of a field from text (tuples as a/b/c), checked against the field's bounds and choices."""
        _, f, default = self.info[name]
        meta = dict(f.metadata)
        if isinstance(default, tuple) and name.endswith("hidden"):
            meta["any_length"] = True
        parse = cli.value_parser(default, meta)
        text = str(text).strip()
        try:
            value = parse(text.replace("/", ",") if isinstance(default, tuple) else text)
        except argparse.ArgumentTypeError as err:
            raise cli.UsageError(f"argument {flag}: {name}: {err}") from None
        if meta.get("choices") and value not in meta["choices"]:
            raise cli.UsageError(f"argument {flag}: {name}: expected one of {', '.join(meta['choices'])}, "
                                 f"got {text!r}")
        return value

    def from_json(self, name: str, value, flag: str):
        """A value from a spec file (numbers, strings, lists for tuples), validated like flag text."""
        if isinstance(value, list):
            text = "/".join(str(v) for v in value)
        elif isinstance(value, bool):
            text = "true" if value else "false"
        else:
            text = str(value)
        return self.parse(name, text, flag)

    def apply(self, cfg: TrainConfig, values: dict) -> TrainConfig:
        """`cfg` with the named fields set."""
        return config.apply_updates(cfg, {self.paths[k]: v for k, v in values.items()}) if values else cfg


def _split_assignment(text: str, flag: str) -> tuple[str, str]:
    name, sep, rest = text.partition("=")
    if not sep or not name.strip() or not rest.strip():
        raise cli.UsageError(f"argument {flag}: expected NAME=VALUES, got {text!r}")
    return name, rest


def parse_grid(text: str, fields: Fields, flag: str = "--grid") -> tuple[str, list]:
    """'NAME=V1,V2' -> (name, [values])."""
    raw, rest = _split_assignment(text, flag)
    name = fields.name(raw, flag)
    values = [fields.parse(name, v, flag) for v in rest.split(",") if v.strip()]
    if not values:
        raise cli.UsageError(f"argument {flag}: {name}: no values")
    return name, values


def parse_distribution(name: str, text: str, fields: Fields, flag: str = "--random") -> Distribution:
    """'loguniform:1e-4:1e-2' (or uniform:LOW:HIGH, choice:V1:V2:...) for field `name`."""
    kind, _, rest = text.strip().partition(":")
    parts = [p for p in rest.split(":")] if rest else []
    if kind not in DISTRIBUTIONS:
        raise cli.UsageError(f"argument {flag}: {name}: expected {', '.join(DISTRIBUTIONS)} as the distribution, "
                             f"got {kind!r}")
    if kind == "choice":
        if not parts or not all(p.strip() for p in parts):
            raise cli.UsageError(f"argument {flag}: {name}: expected choice:V1:V2:..., got {text!r}")
        return Distribution(kind, values=tuple(fields.parse(name, p, flag) for p in parts))
    if len(parts) != 2:
        raise cli.UsageError(f"argument {flag}: {name}: expected {kind}:LOW:HIGH, got {text!r}")
    default = fields.info[name][2]
    if isinstance(default, (bool, str)) or (isinstance(default, tuple) and name.endswith("hidden")):
        raise cli.UsageError(f"argument {flag}: {name}: {kind} needs a numeric field (use choice:V1:V2:...)")
    low, high = (fields.parse(name, p, flag) for p in parts)
    lows, highs = (low if isinstance(low, tuple) else (low,)), (high if isinstance(high, tuple) else (high,))
    if any(lo > hi for lo, hi in zip(lows, highs)):
        raise cli.UsageError(f"argument {flag}: {name}: LOW must be <= HIGH, got {text!r}")
    if kind == "loguniform" and min(lows) <= 0:
        raise cli.UsageError(f"argument {flag}: {name}: loguniform needs LOW > 0, got {text!r}")
    return Distribution(kind, low, high)


def parse_random(text: str, fields: Fields, flag: str = "--random") -> tuple[str, Distribution]:
    """'NAME=DIST:LOW:HIGH' -> (name, Distribution)."""
    raw, rest = _split_assignment(text, flag)
    name = fields.name(raw, flag)
    return name, parse_distribution(name, rest, fields, flag)


def parse_seeds(text: str, base_seed: int = 0) -> tuple[int, ...]:
    """'3' -> base_seed, base_seed + 1, base_seed + 2; '0,4,7' -> those seeds."""
    try:
        if "," in text:
            seeds = tuple(int(p) for p in text.split(",") if p.strip())
        else:
            n = int(text)
            if n < 1:
                raise ValueError
            seeds = tuple(range(base_seed, base_seed + n))
    except ValueError:
        raise cli.UsageError(f"argument --seeds: expected a count >= 1 or comma-separated seeds, got {text!r}") \
            from None
    if not seeds or min(seeds) < 0 or max(seeds) > 2**31 - 1 or len(set(seeds)) != len(seeds):
        raise cli.UsageError(f"argument --seeds: expected distinct seeds between 0 and 2147483647, got {text!r}")
    return seeds


# --- expansion -----------------------------------------------------------------------------------------------------

def _round(v: float) -> float:
    return float(f"{v:.6g}")


def draw(d: Distribution, rng: np.random.Generator, is_int: bool):
    """One value of a distribution (one variate shared by the components of a tuple)."""
    if d.kind == "choice":
        return d.values[int(rng.integers(len(d.values)))]
    u = float(rng.random())
    scalar = not isinstance(d.low, tuple)
    lows = (d.low,) if scalar else d.low
    highs = (d.high,) if scalar else d.high
    if len(lows) != len(highs):
        lows, highs = lows * len(highs) if len(lows) == 1 else lows, highs * len(lows) if len(highs) == 1 else highs
    if d.kind == "uniform":
        vals = [lo + u * (hi - lo) for lo, hi in zip(lows, highs)]
    else:
        vals = [math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo))) for lo, hi in zip(lows, highs)]
    vals = [int(round(v)) if is_int else _round(v) for v in vals]
    return vals[0] if scalar else tuple(vals)


def random_points(spec: SweepSpec, fields: Fields) -> list[dict]:
    """The random-search samples (reproducible from spec.sample_seed; [{}] when nothing is random)."""
    if not spec.random:
        return [{}]
    rng = np.random.default_rng(spec.sample_seed)
    points = []
    for _ in range(spec.num_samples):
        point = {}
        for name, d in spec.random.items():
            default = fields.info[name][2]
            first = default[0] if isinstance(default, tuple) and default else default
            point[name] = draw(d, rng, isinstance(first, int) and not isinstance(first, bool))
        points.append(point)
    return points


def grid_points(grid: dict) -> list[dict]:
    """The Cartesian product of a grid (last name fastest); [{}] for an empty grid."""
    names = list(grid)
    return [dict(zip(names, combo)) for combo in itertools.product(*(grid[n] for n in names))]


def expand(spec: SweepSpec, base: TrainConfig) -> list[Member]:
    """Every member: static points x grid points x random samples x seeds, in that order (seeds fastest).

    Each member's config is validated; a bad combination raises UsageError naming it.
    """
    fields = Fields(base)
    settings = [{**g, **r} for g in grid_points(spec.grid) for r in random_points(spec, fields)]
    members: list[Member] = []
    setting = 0
    for group, static_point in enumerate(grid_points(spec.static_grid)):
        group_base = fields.apply(base, static_point)
        for point in settings:
            values = {**static_point, **point}
            cfg = fields.apply(group_base, point)
            try:
                validate_train(cfg)
                validate_sim(cfg.env.sim)
            except (ValueError, cli.UsageError) as err:
                where = ", ".join(f"{k}={format_value(v)}" for k, v in values.items())
                raise cli.UsageError(f"{err} (member {where})" if where else str(err)) from None
            for seed in spec.seeds:
                members.append(Member(len(members), setting, group, seed, values, cfg))
            setting += 1
    return members


def programs(members: list[Member], members_per_program: int | None = None) -> list[list[Member]]:
    """Members grouped by static point, each group split into programs of at most `members_per_program`."""
    groups: dict[int, list[Member]] = {}
    for m in members:
        groups.setdefault(m.group, []).append(m)
    out = []
    for group in groups.values():
        k = members_per_program or len(group)
        out += [group[i:i + k] for i in range(0, len(group), k)]
    return out


# --- stacking configs ----------------------------------------------------------------------------------------------

def stack_configs(cfgs: list[TrainConfig]) -> TrainConfig:
    """One config whose traced leaves carry a leading population axis (static fields must agree)."""
    return jax.tree.map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *cfgs)


def _python_scalar(x):
    x = np.asarray(x)
    if x.dtype == bool:
        return bool(x)
    if np.issubdtype(x.dtype, np.integer):
        return int(x)
    return float(x)


def unstack_config(stacked: TrainConfig, i: int) -> TrainConfig:
    """Member i of a stacked config with Python scalars again (tuples stay tuples: they are pytree nodes).

    Values come back at the stacked precision (float32 unless x64 is on); the sweep itself keeps each member's
    original config for its outputs.
    """
    return jax.tree.map(lambda x: _python_scalar(x[i]), stacked)


# --- the population program ----------------------------------------------------------------------------------------

def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _stream_key_data(seeds, stream: str) -> np.ndarray:
    return np.stack([np.asarray(jax.random.key_data(stream_key(int(s), stream))) for s in seeds])


class Program:
    """The jitted, vmapped, sharded init / chunk / evaluate of one static configuration.

    Traced values come from the stacked member configs given to each call; `cfg` only fixes the program. The
    state's step counters are kept unbatched (all members advance together), so the trainer's `lax.cond`s on
    them stay real branches under vmap instead of selects that would run both sides.
    """

    def __init__(self, cfg: TrainConfig, mesh=None):
        self.cfg = cfg
        self.mesh = sharding.population_mesh() if mesh is None else mesh
        trainer = make_trainer(cfg)
        self.state_shape = jax.eval_shape(trainer.init, jax.random.key(0), cfg)
        batched = jax.tree.map(lambda _: True, self.state_shape)
        self.batched = batched.replace(step=False, agent=batched.agent.replace(step=False))
        axes = jax.tree.map(lambda b: 0 if b else None, self.batched)
        self.state_specs = jax.tree.map(sharding.spec, self.batched)
        pop = sharding.spec(True)
        smap = lambda f, i, o: jax.shard_map(f, mesh=self.mesh, in_specs=i, out_specs=o, check_vma=False)

        def init(key_data, cfgs):
            state = jax.vmap(trainer.init)(jax.random.wrap_key_data(key_data), cfgs)
            return state.replace(step=state.step[0], agent=state.agent.replace(step=state.agent.step[0]))

        chunk = jax.vmap(trainer.chunk, in_axes=(axes, 0), out_axes=(axes, 0))
        horizon, n = cfg.eval_horizon, cfg.eval_rollouts

        def evaluate_one(c: TrainConfig, actor_params, key):
            sim = eval_sim(c.env, horizon)
            base, base_div, _ = make_rollout(sim, n)(key)
            learned, learned_div, _ = learned_rollout(c.env, c.td3, sim, n, actor_params)(key)
            return base, base_div, learned, learned_div

        def evaluate(cfgs, actor_params, key_data):
            return jax.vmap(evaluate_one)(cfgs, actor_params, jax.random.wrap_key_data(key_data))

        self._init = jax.jit(smap(init, (pop, pop), self.state_specs))
        self._chunk = jax.jit(smap(chunk, (self.state_specs, pop), (self.state_specs, pop)), donate_argnums=0)
        self._evaluate = jax.jit(smap(evaluate, (pop, pop, pop), pop))

    def configs(self, cfgs: list[TrainConfig]):
        """Stacked member configs as global arrays split over the mesh (len(cfgs) must be a multiple of it)."""
        return sharding.put(jax.device_get(stack_configs(cfgs)), self.mesh)

    def init(self, seeds, cfgs_stacked):
        """The population's initial state from per-member seeds."""
        return self._init(sharding.put(_stream_key_data(seeds, "train"), self.mesh), cfgs_stacked)

    def chunk(self, state, cfgs_stacked):
        """One chunk for every member (the state is donated); returns (state, per-member metrics)."""
        return self._chunk(state, cfgs_stacked)

    def evaluate(self, state, seeds, cfgs_stacked):
        """Validation-stream rollouts of L and LRL per member: (base, base_diverged, learned, learned_diverged),
        batched."""
        return self._evaluate(cfgs_stacked, state.agent.actor_params,
                              sharding.put(_stream_key_data(seeds, SELECT_STREAM), self.mesh))

    def host_state(self, state):
        """The state without its replay buffer, keys as key data, gathered to numpy."""
        state = state.replace(buffer=None)
        return sharding.to_host(jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, state))

    def member_state(self, host_state, i: int):
        """Member i of `host_state` as a single-member TrainState (buffer None) for checkpoint.save."""
        template = self.state_shape.replace(buffer=None)
        mask = self.batched.replace(buffer=None)
        pick = jax.tree.map(lambda x, b: x[i] if b else x, host_state, mask)
        return jax.tree.map(lambda t, x: jax.random.wrap_key_data(jnp.asarray(x)) if _is_key(t) else jnp.asarray(x),
                            template, pick)


def train_population(program: Program, members: list[Member], size: int | None = None,
                     on_chunk: Callable[[int, dict, Any], None] | None = None) -> tuple[Any, Any, list[int], list]:
    """Train `members` (one static config) padded to `size` in one program; returns (state, cfgs, seeds, metrics).

    `on_chunk(chunk, metrics_of_real_members, state)` runs after every chunk; metrics are numpy (members,).
    """
    size = size or sharding.padded_size(len(members), program.mesh)
    padded = sharding.pad_list(members, size)
    seeds = [m.seed for m in padded]
    cfgs = program.configs([m.cfg for m in padded])
    state = program.init(seeds, cfgs)
    history = []
    for c in range(program.cfg.num_chunks):
        state, metrics = program.chunk(state, cfgs)
        metrics = {k: np.asarray(v)[:len(members)] for k, v in sharding.to_host(metrics).items()}
        history.append(metrics)
        if on_chunk is not None:
            on_chunk(c, metrics, state)
    return state, cfgs, seeds, history


def evaluation_results(program: Program, state, seeds, cfgs, n_real: int) -> list[dict]:
    """Per real member: `evaluation.comparison` of its validation rollouts, plus "stream": "validation"."""
    base, base_div, learned, learned_div = sharding.to_host(program.evaluate(state, seeds, cfgs))
    return [{**comparison(({k: v[i] for k, v in base.items()}, base_div[i]),
                          ({k: v[i] for k, v in learned.items()}, learned_div[i])), "stream": SELECT_STREAM}
            for i in range(n_real)]


# --- memory ----------------------------------------------------------------------------------------------------------

def _nbytes(shape) -> int:
    total = 0
    for x in jax.tree.leaves(shape):
        size = int(np.prod(x.shape)) if x.shape else 1
        total += size * (8 if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x.dtype.itemsize)
    return total


def member_memory(cfg: TrainConfig) -> dict:
    """Bytes one member holds: replay buffer (the formula) and the rest of the train state (from eval_shape)."""
    from auvjax.env import obs_dim

    state = jax.eval_shape(make_trainer(cfg).init, jax.random.key(0), cfg)
    itemsize = state.buffer.obs.dtype.itemsize
    buffer = cfg.buffer_size * (2 * obs_dim(cfg.env) + ACT_DIM + 2) * itemsize
    rest = _nbytes(state.replace(buffer=None))
    return {"buffer": buffer, "state": rest, "total": buffer + rest}


def available_memory(mesh, max_memory_gb: float | None = None) -> tuple[int, str]:
    """(bytes, where): per accelerator device (the smallest bytes_limit), or this host's memory on CPU."""
    if max_memory_gb is not None:
        where = "per device" if _on_accelerator(mesh) else "on this host"
        return int(max_memory_gb * 1e9), f"{where} (--max-memory-gb)"
    if _on_accelerator(mesh):
        local = [d for d in mesh.devices.flat if d.process_index == jax.process_index()]
        limits = [sharding.device_memory_bytes(d) for d in local]
        if all(v is not None for v in limits):
            return min(limits), f"per {local[0].platform} device"
    return sharding.host_memory_bytes(), "on this host"


def _on_accelerator(mesh) -> bool:
    return next(iter(mesh.devices.flat)).platform != "cpu"


def plan_sizes(plan: list[list[Member]], mesh) -> dict[int, int]:
    """Padded population size per static group: programs of one group share it, hence one compilation."""
    sizes: dict[int, int] = {}
    for p in plan:
        sizes[p[0].group] = max(sizes.get(p[0].group, 0), sharding.padded_size(len(p), mesh))
    return sizes


_MEMORY: dict = {}


def check_memory(plan: list[tuple[TrainConfig, int]], mesh, max_memory_gb: float | None = None) -> dict:
    """Refuse (UsageError) when a program's population would not fit; returns the estimate of the largest one.

    `plan` lists (static config, padded members) per program. On CPU all local devices share the host memory.
    """
    avail, where = available_memory(mesh, max_memory_gb)
    per_device_members = lambda size: size // mesh.size
    local = sum(1 for d in mesh.devices.flat if d.process_index == jax.process_index())
    worst: dict = {}
    for cfg, size in plan:
        if cfg not in _MEMORY:
            _MEMORY[cfg] = member_memory(cfg)
        mem = _MEMORY[cfg]
        held = per_device_members(size) * (1 if _on_accelerator(mesh) else local)
        need = held * mem["total"]
        if not worst or need > worst["need"]:
            worst = {"need": need, "members": size, "held": held, "available": avail, "where": where, **mem}
        if need > avail:
            fit = int(avail // mem["total"])
            total_fit = fit * (mesh.size if _on_accelerator(mesh) else jax.process_count())
            hint = (f"run fewer members per program (--members-per-program {total_fit} or less) or use a smaller "
                    f"--buffer-size" if total_fit >= 1 else
                    f"use a smaller --buffer-size (one member alone needs {_gb(mem['total'])})")
            raise cli.UsageError(
                f"the population needs ~{_gb(need)} {where.split(' (')[0]} ({held} members x {_mb(mem['total'])}: "
                f"replay buffer {_mb(mem['buffer'])} + state {_mb(mem['state'])}) but {_gb(avail)} is available "
                f"{where}; {hint}")
    return worst


def _gb(b) -> str:
    return f"{b / 1e9:.3g} GB"


def _mb(b) -> str:
    return f"{b / 1e6:.3g} MB"


# --- results -----------------------------------------------------------------------------------------------------

def _axis_mean(per_axis: dict) -> float | None:
    vals = [per_axis[a] for a in AXES]
    return None if any(v is None for v in vals) else float(np.mean(vals))


def score(result: dict, select: str = "mse") -> float | None:
    """Mean over x, y, psi of the paired median MSE reduction (whole horizon, or steady with select='steady')."""
    pair = result["paired"]
    return _axis_mean((pair if select == "mse" else pair["steady"])["reduction_median"])


def member_row(m: Member, result: dict, train: dict, select: str) -> dict:
    """A flat record of one member (tuples as lists)."""
    row = {"member": m.index, "setting": m.setting, "group": m.group, "seed": m.seed}
    row.update({k: _jsonable(v) for k, v in m.values.items()})
    row["score"] = score(result, select)
    row["eval_stream"] = result["stream"]
    for ctrl in CONTROLLERS:
        for a in AXES:
            row[f"{ctrl}_mse_{a}"] = result[ctrl]["mse"][a]
        for a in AXES:
            row[f"{ctrl}_steady_{a}"] = result[ctrl]["mse_steady"][a]
        row.update({f"{ctrl}_{o}": result[ctrl]["outcomes"][o] for o in OUTCOMES})
        row.update({f"{ctrl}_control_rate_{a}": result[ctrl]["control_rate"][a] for a in AXES})
    row.update({f"LRL_saturation_{a}": result["LRL"]["saturation_fraction"][a] for a in AXES})
    pair = result["paired"]
    blocks = {"mse": result["reduction"]["mse"], "steady": result["reduction"]["mse_steady"],
              "median": pair["reduction_median"], "median_steady": pair["steady"]["reduction_median"]}
    for kind in REDUCTIONS:
        row.update({f"red_{kind}_{a}": blocks[kind][a] for a in AXES})
    row["paired_n"] = pair["n"]
    row["eval_rollouts"] = result["L"]["num_rollouts"]
    row.update(train)
    return row


def select_best(rows: list[dict]) -> tuple[dict, list[dict]]:
    """(best member row, settings ranked best first) - fewest extra LRL divergences, then highest mean score."""
    settings: dict[int, list[dict]] = {}
    for r in rows:
        settings.setdefault(r["setting"], []).append(r)
    extra = lambda r: max(0, r["LRL_diverged"] - r["L_diverged"])
    value = lambda r: -math.inf if r["score"] is None else r["score"]
    ranked = []
    for sid, rs in settings.items():
        ranked.append({"setting": sid, "members": [r["member"] for r in rs], "seeds": [r["seed"] for r in rs],
                       "extra_diverged": float(np.mean([extra(r) for r in rs])),
                       "score": float(np.mean([value(r) for r in rs])),
                       **{k: float(np.mean([r[k] if r[k] is not None else np.nan for r in rs]))
                          for k in [f"red_{kind}_{a}" for kind in REDUCTIONS for a in AXES]},
                       "rows": rs})
    ranked.sort(key=lambda s: (s["extra_diverged"], -s["score"]))
    best = max(ranked[0]["rows"], key=lambda r: (-extra(r), value(r)))
    return best, ranked


def write_csv(rows: list[dict], path: Path) -> None:
    """members.csv: one row per member (tuples as a/b/c, missing as empty)."""
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else "/".join(map(str, r[k])) if isinstance(r.get(k), list)
                            else r[k]) for k in keys})


def plot_reduction(rows: list[dict], names: list[str], path: Path) -> None:
    """reduction.png: per-axis-mean paired median MSE reduction on the validation stream (whole horizon and steady)
    against each swept hyperparameter."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = names or ["seed"]
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.6), squeeze=False)
    def mean(r, kind):
        value = _axis_mean({a: r[f"red_{kind}_{a}"] for a in AXES})
        return np.nan if value is None else value

    for ax, name in zip(axes[0], names):
        vals = [r[name] for r in rows]
        label = name
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals)
        if not numeric and all(isinstance(v, list) and v and all(isinstance(c, (int, float)) for c in v)
                               for v in vals) and not name.endswith("hidden"):
            comp = next((j for j in range(len(vals[0])) if len({v[j] for v in vals}) > 1), 0)
            vals, label, numeric = [v[comp] for v in vals], f"{name}[{comp}]", True
        if numeric:
            x = np.asarray(vals, float)
        else:
            cats = list(dict.fromkeys(format_value(tuple(v) if isinstance(v, list) else v) for v in vals))
            x = np.asarray([cats.index(format_value(tuple(v) if isinstance(v, list) else v)) for v in vals], float)
            ax.set_xticks(range(len(cats)), cats, rotation=30)
        for kind, label, marker in (("median", "mse", "o"), ("median_steady", "steady", "x")):
            ax.scatter(x, [100 * mean(r, kind) for r in rows], marker=marker, label=label, alpha=0.8)
        if numeric and np.all(x > 0) and x.max() / x.min() > 20:
            ax.set_xscale("log")
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_xlabel(label)
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel("paired median MSE reduction [%]")
    fig.suptitle("validation paired median MSE reduction L -> LRL (mean of x, y, psi) per member", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@dataclasses.dataclass
class SweepResult:
    """What `run_sweep` returns: one row per member, per-member actor params and validation eval, the best member
    (chosen on validation), its test-stream eval `best_test`, the ranked settings."""

    rows: list
    actors: dict
    evals: list
    best: dict
    best_test: dict
    ranked: list
    seconds: float


def run_sweep(spec: SweepSpec, members: list[Member], out: Path | None = None, mesh=None, progress: bool = False,
              max_memory_gb: float | None = None, plot: bool = True) -> SweepResult:
    """Train and evaluate every member, program by program; write the outputs to `out` (process 0) if given."""
    mesh = sharding.population_mesh() if mesh is None else mesh
    plan = programs(members, spec.members_per_program)
    sizes = plan_sizes(plan, mesh)
    check_memory([(p[0].cfg, sizes[p[0].group]) for p in plan], mesh, max_memory_gb)
    writer = jax.process_index() == 0 and out is not None
    if writer:
        out.mkdir(parents=True, exist_ok=True)
        (out / "curves.jsonl").write_text("")
    bar = Progress(sum(p[0].cfg.num_chunks for p in plan), 0, progress and jax.process_index() == 0)
    compiled: dict[int, Program] = {}
    rows, evals, actors, host_states = [], [], {}, {}
    t_start = time.perf_counter()
    for pi, prog_members in enumerate(plan):
        group = prog_members[0].group
        if group not in compiled:
            compiled[group] = Program(prog_members[0].cfg, mesh)
        program = compiled[group]
        n = len(prog_members)
        if progress and jax.process_index() == 0:
            print(f"program {pi + 1}/{len(plan)}: {n} members (padded to {sizes[group]}) on {mesh.size} device(s)"
                  + "".join(f", {k}={format_value(v)}" for k, v in prog_members[0].values.items()
                            if k in spec.static_grid), file=sys.stderr)
        t0 = time.perf_counter()
        log = open(out / "curves.jsonl", "a") if writer else None

        def on_chunk(c, metrics, state, prog_members=prog_members, log=log):
            wall = time.perf_counter() - t_start
            if log is not None:
                steps = (c + 1) * program.cfg.chunk_steps
                for i, m in enumerate(prog_members):
                    line = {"member": m.index, "program": pi, "chunk": c, "vector_steps": steps, "wall_s": wall}
                    line.update({k: float(v[i]) for k, v in metrics.items()})
                    log.write(json.dumps(line) + "\n")
                log.flush()
            summary = {k: float(np.mean(v)) for k, v in metrics.items()}
            summary["diverged"] = float(np.sum(metrics["diverged"]))
            bar.update(summary)

        state, cfgs, seeds, history = train_population(program, prog_members, sizes[group], on_chunk)
        train_s = time.perf_counter() - t0
        if log is not None:
            log.close()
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
            host_states[m.index] = (pi, i)
        host_states[("program", pi)] = (program, host)
    seconds = time.perf_counter() - t_start
    best, ranked = select_best(rows)
    result = SweepResult(rows, actors, evals, best, report_eval(members[best["member"]], actors[best["member"]]),
                         ranked, seconds)
    if writer:
        pi, i = host_states[best["member"]]
        program, host = host_states[("program", pi)]
        write_outputs(out, spec, members, result, program.member_state(host, i), mesh, plot)
    return result


def report_eval(m: Member, actor_params) -> dict:
    """`evaluation.compare` of a member on its seed's test stream (every process computes it), plus "stream"."""
    cfg = m.cfg
    return {**compare(cfg.env, cfg.td3, actor_params, stream_key(m.seed, REPORT_STREAM), cfg.eval_rollouts,
                      cfg.eval_horizon), "stream": REPORT_STREAM}


def write_outputs(out: Path, spec: SweepSpec, members: list[Member], result: SweepResult, best_state, mesh,
                  plot: bool = True) -> None:
    """members.csv/json, actors.msgpack, best_config.json + config.json, best/, reduction.png, sweep.json."""
    from flax import serialization

    rows = result.rows
    (out / "members.json").write_text(json.dumps([{**r, "eval": e} for r, e in zip(rows, result.evals)], indent=1))
    write_csv(rows, out / "members.csv")
    (out / "actors.msgpack").write_bytes(serialization.msgpack_serialize(
        {str(k): v for k, v in result.actors.items()}))
    best_member = members[result.best["member"]]
    cfg_dict = config.config_to_dict(best_member.cfg)
    for name in ("best_config.json", checkpoint.CONFIG):
        (out / name).write_text(json.dumps(cfg_dict, indent=2))
    best_dir = out / "best"
    checkpoint.save(best_dir, best_state, best_member.cfg, include_buffer=False)
    (best_dir / "run.json").write_text(json.dumps({"seed": best_member.seed, "save_buffer": False}))
    (best_dir / "eval.json").write_text(json.dumps({**result.best_test, "seed": best_member.seed,
                                                    "member": best_member.index,
                                                    "values": {k: _jsonable(v) for k, v in best_member.values.items()}},
                                                   indent=2))
    swept = list(dict.fromkeys(k for m in members for k in m.values))
    (out / "sweep.json").write_text(json.dumps({**spec.to_dict(), "swept": swept, "num_members": len(members),
                                                "select_stream": SELECT_STREAM, "report_stream": REPORT_STREAM,
                                                "devices": mesh.size, "processes": jax.process_count(),
                                                "seconds": result.seconds}, indent=2))
    if plot:
        plot_reduction(rows, swept, out / "reduction.png")


# --- command line ------------------------------------------------------------------------------------------------

def _load_spec(path: str) -> dict:
    try:
        data = json.loads(Path(path).read_text())
    except OSError as err:
        raise cli.UsageError(f"argument --spec: cannot read {path}: {err.strerror}") from None
    except json.JSONDecodeError as err:
        raise cli.UsageError(f"argument --spec: {path} is not valid JSON ({err.msg} at line {err.lineno})") from None
    if not isinstance(data, dict):
        raise cli.UsageError(f"argument --spec: {path} must hold a JSON object")
    bad = [k for k in data if k not in SPEC_KEYS]
    if bad:
        raise cli.UsageError(f"argument --spec: unknown key {bad[0]!r} (allowed: {', '.join(SPEC_KEYS)})")
    return data


def build_parser(base: TrainConfig) -> cli.ArgumentParser:
    """The sweep's flags plus every train config flag (for the base config)."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--preset", default=None, choices=sorted(PRESETS),
                   help=f"base configuration that the other flags modify [default: the spec's, else {DEFAULT_PRESET}]")
    p.add_argument("--spec", default=None, metavar="FILE", help="JSON sweep description (flags given here win)")
    p.add_argument("--grid", action="append", default=[], metavar="NAME=V1,V2",
                   help="grid over a traced field (repeatable: Cartesian product); tuples as a/b/c")
    p.add_argument("--random", action="append", default=[], metavar="NAME=DIST:LOW:HIGH",
                   help="random search over a traced field: uniform, loguniform or choice:V1:V2:...")
    p.add_argument("--num-samples", type=cli.bounded(int, 1, 10**6), default=None,
                   metavar="N", help="random samples (each combined with every grid point) [default: 1]")
    p.add_argument("--static-grid", action="append", default=[], metavar="NAME=V1,V2",
                   help="grid over a static field: an outer loop over separately compiled programs")
    p.add_argument("--seeds", default=None, metavar="N|S1,S2",
                   help="training seeds per setting: a count (from --seed) or a list [default: 1]")
    p.add_argument("--seed", type=cli.bounded(int, 0, 2**31 - 1), default=None,
                   help="first seed when --seeds is a count [default: 0]")
    p.add_argument("--sample-seed", type=cli.bounded(int, 0, 2**63 - 1),
                   default=None, help="seed of the random-search draws [default: 0]")
    p.add_argument("--members-per-program", type=cli.bounded(int, 1, 10**7),
                   default=None, metavar="K", help="at most K members per compiled program [default: all]")
    p.add_argument("--max-memory-gb", type=cli.bounded(float, 0.0), default=None,
                   metavar="GB", help="memory assumed available (per device on accelerators, per host on CPU)")
    p.add_argument("--select", choices=SELECT, default=None,
                   help="best-member criterion on the validation stream: mean over x, y, psi of the paired median "
                        "reduction of the whole-horizon (mse) or steady MSE [default: mse]")
    p.add_argument("--out", default=None, help="output folder [default: runs/sweep-<preset>-<time>]")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plot", action="store_true", help="skip reduction.png")
    p.add_argument("--dry-run", action="store_true", help="list the members and the memory estimate, train nothing")
    p.add_argument("--distributed", action="store_true", help="multi-host: call jax.distributed.initialize() first")
    p.add_argument("--coordinator-address", default=None, metavar="HOST:PORT", help="with --distributed")
    p.add_argument("--num-processes", type=int, default=None, metavar="N", help="with --distributed")
    p.add_argument("--process-id", type=int, default=None, metavar="I", help="with --distributed")
    cli.add_config_flags(p, base)
    return p


def parse(argv) -> tuple[SweepSpec, list[Member], TrainConfig, argparse.Namespace]:
    """Flags (and --spec) -> (spec, members, base config, args); bad input exits 2 with one line."""
    pre = cli.ArgumentParser(prog=PROG, add_help=False)
    pre.add_argument("--preset", default=None, choices=sorted(PRESETS))
    pre.add_argument("--spec", default=None)
    known, _ = pre.parse_known_args(argv)
    try:
        data = _load_spec(known.spec) if known.spec else {}
    except cli.UsageError as err:
        cli.fail(PROG, str(err))
    preset = known.preset or data.get("preset", DEFAULT_PRESET)
    if preset not in PRESETS:
        cli.fail(PROG, f"argument --spec: preset: expected one of {', '.join(sorted(PRESETS))}, got {preset!r}")
    parser = build_parser(preset_config(preset))
    args = parser.parse_args(argv)
    try:
        spec, members, base = _resolve(data, args, preset)
    except cli.UsageError as err:
        cli.fail(PROG, str(err))
    return spec, members, base, args


def _resolve(data: dict, args, preset: str) -> tuple[SweepSpec, list[Member], TrainConfig]:
    base = preset_config(preset)
    fields = Fields(base)
    if not isinstance(data.get("base", {}), dict):
        raise cli.UsageError("argument --spec: base must map field names to values")
    spec_base = {}
    for raw, v in data.get("base", {}).items():
        name = fields.name(raw, "--spec base")
        spec_base[name] = fields.from_json(name, v, "--spec base")
    base = fields.apply(base, spec_base)
    flag_base = {k[5:].split("__")[-1] for k, v in vars(args).items() if k.startswith("cfg__") and v is not None}
    base = cli.config_from_args(base, args)

    def from_spec(key: str, static: bool) -> dict:
        entry = data.get(key, {})
        if not isinstance(entry, dict):
            raise cli.UsageError(f"argument --spec: {key} must map field names to lists of values")
        out = {}
        for raw, vs in entry.items():
            name = fields.name(raw, f"--spec {key}")
            if not isinstance(vs, list) or not vs:
                raise cli.UsageError(f"argument --spec: {key}: {name}: expected a non-empty list of values")
            out[name] = [fields.from_json(name, v, f"--spec {key}") for v in vs]
        return out

    grid = from_spec("grid", False)
    grid.update(dict(parse_grid(t, fields) for t in args.grid))
    static_grid = from_spec("static_grid", True)
    static_grid.update(dict(parse_grid(t, fields, "--static-grid") for t in args.static_grid))
    random: dict = {}
    rand_entry = data.get("random", {})
    if not isinstance(rand_entry, dict):
        raise cli.UsageError("argument --spec: random must map field names to 'DIST:LOW:HIGH' strings")
    for raw, v in rand_entry.items():
        name = fields.name(raw, "--spec random")
        if isinstance(v, dict):
            v = f"{v.get('dist', '')}:" + (":".join(map(str, v.get("values", []))) if v.get("dist") == "choice"
                                          else f"{_text(v.get('low'))}:{_text(v.get('high'))}")
        random[name] = parse_distribution(name, str(v), fields, "--spec random")
    random.update(dict(parse_random(t, fields) for t in args.random))

    for flag, table in (("--grid", grid), ("--random", random)):
        for name in table:
            if fields.is_static(name):
                raise cli.UsageError(f"argument {flag}: {name} is static (it shapes the compiled program); sweep it "
                                     f"with --static-grid {name}=V1,V2 (an outer loop over programs)")
    for name in static_grid:
        if not fields.is_static(name):
            raise cli.UsageError(f"argument --static-grid: {name} is traced; sweep it with --grid (one program)")
    for name in set(grid) & set(random):
        raise cli.UsageError(f"argument --random: {name} is also in --grid; sweep it one way")
    for name in flag_base & (set(grid) | set(random) | set(static_grid)):
        raise cli.UsageError(f"argument {cli.flag_name(name)}: {name} is also swept; give it once")
    if len(args.grid) != len({parse_grid(t, fields)[0] for t in args.grid}):
        raise cli.UsageError("argument --grid: a field is given twice; list all its values in one --grid")

    num_samples = args.num_samples if args.num_samples is not None else data.get("num_samples", 1)
    if args.num_samples is not None and not random:
        raise cli.UsageError("argument --num-samples: needs --random")
    if not isinstance(num_samples, int) or num_samples < 1:
        raise cli.UsageError(f"argument --spec: num_samples must be a positive integer, got {num_samples!r}")
    seed0 = args.seed if args.seed is not None else data.get("seed", 0)
    if args.seeds is not None:
        seeds = parse_seeds(args.seeds, seed0)
    else:
        s = data.get("seeds", 1)
        if isinstance(s, list):
            if not s or not all(isinstance(v, int) and not isinstance(v, bool) for v in s):
                raise cli.UsageError(f"argument --spec: seeds must be a count or a list of integers, got {s!r}")
            seeds = parse_seeds(",".join(map(str, s)) + ",", seed0)
        elif isinstance(s, int) and not isinstance(s, bool):
            seeds = parse_seeds(str(s), seed0)
        else:
            raise cli.UsageError(f"argument --spec: seeds must be a count or a list of integers, got {s!r}")
    mpp = args.members_per_program if args.members_per_program is not None else data.get("members_per_program")
    if mpp is not None and (not isinstance(mpp, int) or mpp < 1):
        raise cli.UsageError(f"argument --spec: members_per_program must be a positive integer, got {mpp!r}")
    select = args.select or data.get("select", "mse")
    if select not in SELECT:
        raise cli.UsageError(f"argument --spec: select: expected one of {', '.join(SELECT)}, got {select!r}")
    sample_seed = args.sample_seed if args.sample_seed is not None else data.get("sample_seed", 0)
    spec = SweepSpec(preset=preset, base={**spec_base, **{n: _get(base, fields, n) for n in flag_base}}, grid=grid,
                     random=random, num_samples=num_samples, static_grid=static_grid, seeds=seeds,
                     sample_seed=int(sample_seed), members_per_program=mpp, select=select)
    return spec, expand(spec, base), base


def _text(v) -> str:
    return "/".join(map(str, v)) if isinstance(v, list) else str(v)


def _get(cfg, fields: Fields, name: str):
    obj = cfg
    for p in fields.paths[name]:
        obj = getattr(obj, p)
    return obj


def _distributed_init(argv) -> None:
    pre = cli.ArgumentParser(prog=PROG, add_help=False)
    pre.add_argument("--distributed", action="store_true")
    pre.add_argument("--coordinator-address", default=None)
    pre.add_argument("--num-processes", type=int, default=None)
    pre.add_argument("--process-id", type=int, default=None)
    known, _ = pre.parse_known_args(argv)
    if known.distributed:
        jax.distributed.initialize(coordinator_address=known.coordinator_address,
                                   num_processes=known.num_processes, process_id=known.process_id)


def main(argv=None) -> int:
    """CLI entry point."""
    argv = sys.argv[1:] if argv is None else list(argv)
    _distributed_init(argv)  # before anything asks jax for its devices
    spec, members, base, args = parse(argv)
    mesh = sharding.population_mesh()
    out = Path(args.out or f"runs/sweep-{spec.preset}-{time.strftime('%Y%m%d-%H%M%S')}")
    plan = programs(members, spec.members_per_program)
    sizes = plan_sizes(plan, mesh)
    try:
        estimate = check_memory([(p[0].cfg, sizes[p[0].group]) for p in plan], mesh, args.max_memory_gb)
    except cli.UsageError as err:
        cli.fail(PROG, str(err))
    lead = jax.process_index() == 0
    if lead:
        print(f"sweep: {len(members)} members ({len({m.setting for m in members})} settings x {len(spec.seeds)} "
              f"seeds) in {len(plan)} program(s) on {mesh.size} device(s); largest program ~{_gb(estimate['need'])} "
              f"({_mb(estimate['total'])} per member) of {_gb(estimate['available'])} available -> {out}",
              file=sys.stderr)
    if args.dry_run:
        if lead:
            for m in members:
                print(f"member {m.index}: setting {m.setting} group {m.group} seed {m.seed} "
                      + " ".join(f"{k}={format_value(v)}" for k, v in m.values.items()))
        return 0
    result = run_sweep(spec, members, out, mesh, progress=not args.no_progress, max_memory_gb=args.max_memory_gb,
                       plot=not args.no_plot)
    if lead:
        print(format_summary(result, members))
        print(f"{len(members)} members in {result.seconds:.1f} s; wrote {out}/members.csv, members.json, "
              f"curves.jsonl, best_config.json, best/ and reduction.png")
    return 0


def format_summary(result: SweepResult, members: list[Member], top: int = 10) -> str:
    """The settings ranked on the validation stream (top ones), then the best member's test-stream numbers, as text."""
    pct = lambda x: "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:+.1f}%"
    lines = [f"settings ranked on the {SELECT_STREAM} stream (score: mean over {', '.join(AXES)} of the paired "
             f"median MSE reduction; med = whole horizon, st = steady window)",
             f"{'rank':>4} {'setting':>7} {'seeds':>5} {'score':>8} {'extra div':>9}  "
             + " ".join(f"{'med ' + a:>8}" for a in AXES) + "  " + " ".join(f"{'st ' + a:>8}" for a in AXES)
             + "  values"]
    for rank, s in enumerate(result.ranked[:top]):
        m = members[s["members"][0]]
        vals = " ".join(f"{k}={format_value(v)}" for k, v in m.values.items()) or "(base)"
        lines.append(f"{rank + 1:>4} {s['setting']:>7} {len(s['seeds']):>5} "
                     f"{pct(s['score'] if math.isfinite(s['score']) else None):>8} {s['extra_diverged']:>9.2f}  "
                     + " ".join(f"{pct(s[f'red_median_{a}']):>8}" for a in AXES) + "  "
                     + " ".join(f"{pct(s[f'red_median_steady_{a}']):>8}" for a in AXES) + f"  {vals}")
    b, t = result.best, result.best_test
    m = members[b["member"]]
    lines.append(f"best member {b['member']} (setting {b['setting']}, seed {b['seed']}): "
                 + (" ".join(f"{k}={format_value(v)}" for k, v in m.values.items()) or "(base config)")
                 + f"; {SELECT_STREAM} score {pct(b['score'])}")
    lines.append(f"best member on its {t['stream']} stream ({t['L']['num_rollouts']} rollouts, never used to choose):")
    lines.append(format_paired(t["paired"]))
    lines += [f"  outcomes {c}: " + ", ".join(f"{o} {t[c]['outcomes'][o]}" for o in OUTCOMES) for c in CONTROLLERS]
    return "\n".join(lines)

if __name__ == "__main__":
    raise SystemExit(main())
