"""The population: every static point x grid point x random sample x seed as a member with its full config, and
the members grouped into compiled programs."""
from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np

from auvjax import cli
from auvjax.residual import sizes_to_base
from auvjax.rollout import validate as validate_sim
from auvjax.sweep.spec import Distribution, Fields, SweepSpec, format_value
from auvjax.trainer import TrainConfig
from auvjax.trainer import validate as validate_train


@dataclasses.dataclass
class Member:
    """One member of the population: its swept values, seed and full config."""

    index: int
    setting: int  # the hyperparameter point (members differing only in seed share it)
    group: int  # the static point (members of one group share a compiled program)
    seed: int
    values: dict
    cfg: TrainConfig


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
    vals = [int(round(v)) if is_int else float(f"{v:.6g}") for v in vals]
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
                if sizes_to_base(cfg):
                    raise cli.UsageError("argument --scale-from-base / --reward-from-base / --rate-from-base: the "
                                         "sweep does not size members to their base law (size one run with python "
                                         "-m auvjax.train and sweep its config.json values)")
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
