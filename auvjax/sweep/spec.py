"""The sweep description: swept config fields, their values and distributions, seeds, and the spec file.

Everything here is plain Python (no JAX operation), so a bad flag or spec fails in one line before any device
starts. Bounds are checked before anything is built from them (a huge seed count is refused, not allocated).
"""
from __future__ import annotations

import argparse
import dataclasses
import difflib
import math
from typing import Any

from auvjax import cli, config, files
from auvjax.config import json_value
from auvjax.train import DEFAULT_PRESET, preset_config
from auvjax.trainer import TrainConfig

PROG = "python -m auvjax.sweep"
DISTRIBUTIONS = ("uniform", "loguniform", "choice")
SELECT = ("mse", "steady")
SPEC_KEYS = ("preset", "base", "grid", "random", "num_samples", "static_grid", "seeds", "seed", "sample_seed",
             "members_per_program", "select")
# Every member is scored on the first stream (it chooses); only the winner is evaluated on the second (reported).
SELECT_STREAM, REPORT_STREAM = "validation", "test"
MAX_SEED = 2**31 - 1
MAX_SAMPLE_SEED = 2**63 - 1
MAX_MEMBERS = 10**6  # members of one sweep (settings x seeds), and so the largest seed count
MAX_PER_PROGRAM = 10**7
MAX_SPEC_BYTES = 1 << 20  # a spec file is read no further (--spec /dev/zero)
MAX_SPEC_DEPTH = 8  # lists and objects nested deeper than any spec needs (a random choice of tuples is 5)


@dataclasses.dataclass(frozen=True)
class Distribution:
    """A random-search distribution: uniform / loguniform between low and high, or a choice among values."""

    kind: str
    low: Any = None
    high: Any = None
    values: tuple = ()

    def text(self) -> str:
        """The flag form: 'kind:low:high' or 'choice:v1:v2:...'."""
        parts = self.values if self.kind == "choice" else (self.low, self.high)
        return ":".join([self.kind, *(format_value(v, exact=True) for v in parts)])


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
        """Strict-JSON-able form, readable again as a spec file (distributions as 'kind:low:high' text)."""
        values = lambda table: {k: [json_value(v) for v in vs] for k, vs in table.items()}
        return {"preset": self.preset, "base": {k: json_value(v) for k, v in self.base.items()},
                "grid": values(self.grid), "random": {k: d.text() for k, d in self.random.items()},
                "num_samples": self.num_samples, "static_grid": values(self.static_grid), "seeds": list(self.seeds),
                "sample_seed": self.sample_seed, "members_per_program": self.members_per_program,
                "select": self.select}

    def log_fields(self) -> set[str]:
        """Swept fields whose values are best shown on a log axis: log-uniform draws, and grids of positive
        numbers spanning a factor of 10 or more (tuples by their first component that varies)."""
        logs = {name for name, d in self.random.items() if d.kind == "loguniform"}
        for name, values in {**self.grid, **self.static_grid}.items():
            numbers = (varying_component(values) or ([], None))[0]
            if numbers and min(numbers) > 0 and max(numbers) >= 10 * min(numbers):
                logs.add(name)
        return logs


def varying_component(values: list) -> tuple[list[float], int | None] | None:
    """Numbers standing for `values` and the tuple component they come from: the values themselves (component
    None), or for tuples their first component that varies; None for anything else (booleans, strings, network
    sizes of different lengths)."""
    number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
    if values and all(number(v) for v in values):
        return [float(v) for v in values], None
    if values and all(isinstance(v, (tuple, list)) and v and all(number(c) for c in v) for v in values) \
            and len({len(v) for v in values}) == 1:
        comp = next((j for j in range(len(values[0])) if len({v[j] for v in values}) > 1), 0)
        return [float(v[comp]) for v in values], comp
    return None


def format_value(v, exact: bool = False) -> str:
    """A value as flag text: tuples and lists joined by '/', booleans true/false, floats in short form (`exact`:
    the shortest text that reads back as the same float)."""
    if isinstance(v, (tuple, list)):
        return "/".join(format_value(x, exact) for x in v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if exact else f"{v:g}"
    return str(v)


def shown(v, limit: int = 60) -> str:
    """repr(v) cut to `limit` characters, for an error line."""
    text = repr(v)
    return text if len(text) <= limit else text[:limit - 3] + "..."


class Fields:
    """The config's leaf fields by name: path, dataclass field, default, static or not."""

    def __init__(self, base: TrainConfig):
        self.base = base
        self.paths = config.field_paths(base)
        self.info = {path[-1]: (path, f, default) for path, f, default in config.config_fields(base)}

    def name(self, raw, flag: str) -> str:
        """Validate a field name (hyphens allowed); unknown names raise UsageError with a suggestion."""
        name = str(raw).strip().replace("-", "_")
        if name not in self.paths:
            close = difflib.get_close_matches(name, list(self.paths), n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise cli.UsageError(f"argument {flag}: unknown config field {str(raw).strip()!r}{hint}")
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
        if isinstance(value, (dict, type(None))):
            raise cli.UsageError(f"argument {flag}: {name}: expected a number, string or list, got {shown(value)}")
        return self.parse(name, format_value(value, exact=True), flag)

    def apply(self, cfg: TrainConfig, values: dict) -> TrainConfig:
        """`cfg` with the named fields set."""
        return config.apply_updates(cfg, {self.paths[k]: v for k, v in values.items()}) if values else cfg

    def get(self, cfg: TrainConfig, name: str):
        """The value of field `name` in `cfg`."""
        for p in self.paths[name]:
            cfg = getattr(cfg, p)
        return cfg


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
    parts = rest.split(":") if rest else []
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


SEEDS_ALLOWED = f"a count between 1 and {MAX_MEMBERS} or distinct seeds between 0 and {MAX_SEED}"


def seed_count(n: int, first: int, flag: str = "--seeds") -> tuple[int, ...]:
    """Seeds first, first + 1, ..., first + n - 1; the count and the last seed are checked before building them."""
    if not 1 <= n <= MAX_MEMBERS:
        raise cli.UsageError(f"argument {flag}: expected {SEEDS_ALLOWED}, got the count {n}")
    if first + n - 1 > MAX_SEED:
        raise cli.UsageError(f"argument {flag}: {n} seeds from {first} pass {MAX_SEED}; use a smaller count or "
                             f"--seed")
    return tuple(range(first, first + n))


def seed_list(seeds: list, flag: str = "--seeds") -> tuple[int, ...]:
    """Explicit seeds: distinct integers between 0 and MAX_SEED."""
    if not seeds or len(seeds) > MAX_MEMBERS or not all(_is_int(s) and 0 <= s <= MAX_SEED for s in seeds) \
            or len(set(seeds)) != len(seeds):
        raise cli.UsageError(f"argument {flag}: expected {SEEDS_ALLOWED}, got {shown(seeds)}")
    return tuple(seeds)


def parse_seeds(text: str, first: int = 0, flag: str = "--seeds") -> tuple[int, ...]:
    """'3' -> first, first + 1, first + 2; '0,4,7' -> those seeds."""
    try:
        if "," in text:
            return seed_list([int(p) for p in text.split(",") if p.strip()], flag)
        n = int(text)
    except ValueError:
        raise cli.UsageError(f"argument {flag}: expected {SEEDS_ALLOWED}, got {text!r}") from None
    return seed_count(n, first, flag)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def spec_int(data: dict, key: str, low: int, high: int, default: int | None) -> int | None:
    """The spec's integer `key` (default when absent); any other type or a value outside [low, high] is a
    UsageError naming the key and the range."""
    value = data.get(key, default)
    if value is None and default is None:
        return None
    if not _is_int(value) or not low <= value <= high:
        raise cli.UsageError(f"argument --spec: {key}: expected an integer between {low} and {high}, "
                             f"got {shown(value)}")
    return value


def spec_choice(data: dict, key: str, choices, default: str) -> str:
    """The spec's string `key`, one of `choices` (default when absent); UsageError otherwise."""
    value = data.get(key, default)
    if not isinstance(value, str) or value not in choices:
        raise cli.UsageError(f"argument --spec: {key}: expected one of {', '.join(sorted(choices))}, "
                             f"got {shown(value)}")
    return value


def read_spec(path: str) -> dict:
    """A spec file: a strict-JSON object of at most MAX_SPEC_BYTES, nested at most MAX_SPEC_DEPTH deep, with only
    SPEC_KEYS and no key twice in any object; UsageError (one line) for anything else."""
    try:
        data = files.read_json(path, max_bytes=MAX_SPEC_BYTES, unique_keys=True, max_depth=MAX_SPEC_DEPTH)
    except files.FileFormatError as err:
        raise cli.UsageError(f"argument --spec: {err}") from None
    if not isinstance(data, dict):
        raise cli.UsageError(f"argument --spec: {path} must hold a JSON object")
    bad = [k for k in data if k not in SPEC_KEYS]
    if bad:
        raise cli.UsageError(f"argument --spec: unknown key {shown(bad[0])} (allowed: {', '.join(SPEC_KEYS)})")
    return data


def _table(data: dict, key: str, fields: Fields) -> dict:
    """A spec's grid or static_grid: field name -> non-empty list of values."""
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


def _random_table(data: dict, fields: Fields) -> dict:
    """A spec's random: field name -> 'DIST:LOW:HIGH' text or {'dist', 'low', 'high' | 'values'}."""
    entry = data.get("random", {})
    if not isinstance(entry, dict):
        raise cli.UsageError("argument --spec: random must map field names to 'DIST:LOW:HIGH' strings")
    out = {}
    for raw, v in entry.items():
        name = fields.name(raw, "--spec random")
        if isinstance(v, dict):
            allowed = ("dist", "values") if v.get("dist") == "choice" else ("dist", "low", "high")
            bad = [k for k in v if k not in allowed]
            if bad:
                raise cli.UsageError(f"argument --spec: random: {name}: unknown key {shown(bad[0])} (allowed for "
                                     f"dist {shown(v.get('dist'))}: {', '.join(allowed)})")
            parts = v.get("values", []) if v.get("dist") == "choice" else [v.get("low"), v.get("high")]
            v = ":".join([str(v.get("dist", "")), *(format_value(p, exact=True) for p in parts)])
        if not isinstance(v, str):
            raise cli.UsageError(f"argument --spec: random: {name}: expected 'DIST:LOW:HIGH', got {shown(v)}")
        out[name] = parse_distribution(name, v, fields, "--spec random")
    return out


def num_settings(grid: dict, random: dict, num_samples: int, static_grid: dict) -> int:
    """How many hyperparameter points the grids and samples make (computed, not built)."""
    return math.prod(len(v) for v in (*grid.values(), *static_grid.values())) * (num_samples if random else 1)


def _seeds(data: dict, args: argparse.Namespace) -> tuple[int, ...]:
    """The training seeds: --seeds (a count from --seed, or a list), else the spec's `seeds` and `seed`."""
    first = args.seed if args.seed is not None else spec_int(data, "seed", 0, MAX_SEED, 0)
    if args.seeds is not None:
        return parse_seeds(args.seeds, first)
    s = data.get("seeds", 1)
    if isinstance(s, list):
        return seed_list(s, "--spec: seeds")
    if _is_int(s):
        return seed_count(s, first, "--spec: seeds")
    raise cli.UsageError(f"argument --spec: seeds: expected {SEEDS_ALLOWED}, got {shown(s)}")


def resolve(data: dict, args: argparse.Namespace, preset: str) -> tuple[SweepSpec, TrainConfig]:
    """The spec file's `data` and the parsed flags (flags win) -> (spec, base config); UsageError on bad input."""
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

    grid = _table(data, "grid", fields)
    flag_grid = [parse_grid(t, fields) for t in args.grid]
    if len(flag_grid) != len({name for name, _ in flag_grid}):
        raise cli.UsageError("argument --grid: a field is given twice; list all its values in one --grid")
    grid.update(flag_grid)
    static_grid = _table(data, "static_grid", fields)
    static_grid.update(parse_grid(t, fields, "--static-grid") for t in args.static_grid)
    random = _random_table(data, fields)
    random.update(parse_random(t, fields) for t in args.random)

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

    if args.num_samples is not None and not random:
        raise cli.UsageError("argument --num-samples: needs --random")
    num_samples = args.num_samples if args.num_samples is not None else spec_int(data, "num_samples", 1,
                                                                                  MAX_MEMBERS, 1)
    seeds = _seeds(data, args)
    points = num_settings(grid, random, num_samples, static_grid)
    if points * len(seeds) > MAX_MEMBERS:
        raise cli.UsageError(f"argument --seeds: {points} settings x {len(seeds)} seeds = {points * len(seeds)} "
                             f"members; at most {MAX_MEMBERS} (fewer seeds, samples or grid values)")
    mpp = args.members_per_program if args.members_per_program is not None else \
        spec_int(data, "members_per_program", 1, MAX_PER_PROGRAM, None)
    sample_seed = args.sample_seed if args.sample_seed is not None else \
        spec_int(data, "sample_seed", 0, MAX_SAMPLE_SEED, 0)
    spec = SweepSpec(preset=preset, base={**spec_base, **{n: fields.get(base, n) for n in flag_base}}, grid=grid,
                     random=random, num_samples=num_samples, static_grid=static_grid, seeds=seeds,
                     sample_seed=sample_seed, members_per_program=mpp,
                     select=args.select or spec_choice(data, "select", SELECT, "mse"))
    return spec, base
