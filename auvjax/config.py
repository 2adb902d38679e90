"""Config building blocks: fields that carry help text, a static/traced split and bounds for the CLI; walking
nested configs, setting fields by path, and converting them to and from strict-JSON dicts."""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

from flax import struct


def field(
    default: Any,
    help: str,
    *,
    static: bool = False,
    choices: Sequence[str] | None = None,
    low: float | None = None,
    high: float | None = None,
    flag: bool = True,
):
    """A config field: `static` ones shape the compiled program, the others are traced (a sweep may vmap them).

    `low`/`high` bound numeric values (inclusive), `choices` lists allowed strings; the CLI enforces both.
    `flag=False` keeps the field out of the command line.
    """
    meta = {"help": help, "choices": tuple(choices) if choices else None, "low": low, "high": high, "flag": flag}
    return struct.field(pytree_node=not static, default=default, metadata=meta)


def _is_config(value) -> bool:
    return dataclasses.is_dataclass(value) and not isinstance(value, type)


def config_fields(cfg, prefix=()):
    """Yield (path, dataclass field, default) for every leaf field of a nested config."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if _is_config(value):
            yield from config_fields(value, prefix + (f.name,))
        elif f.metadata.get("flag", True):
            yield prefix + (f.name,), f, value


def apply_updates(cfg, updates: dict[tuple, Any]):
    """Set nested fields by path, e.g. {('plant', 'eps_mass'): 0.2}."""
    direct = {p[0]: v for p, v in updates.items() if len(p) == 1}
    nested: dict[str, dict] = {}
    for p, v in updates.items():
        if len(p) > 1:
            nested.setdefault(p[0], {})[p[1:]] = v
    for name, sub in nested.items():
        direct[name] = apply_updates(getattr(cfg, name), sub)
    return cfg.replace(**direct) if direct else cfg


def field_paths(cfg) -> dict[str, tuple]:
    """Map each leaf field name to its path inside a nested config (names are unique across a config)."""
    paths: dict[str, tuple] = {}
    for path, f, _ in config_fields(cfg):
        if f.name in paths:
            raise ValueError(f"config field name {f.name!r} is not unique")
        paths[f.name] = path
    return paths


def json_value(v):
    """Strict-JSON form of a config value: tuples as lists, non-finite floats as the strings 'inf', '-inf', 'nan'."""
    if isinstance(v, tuple):
        return [json_value(x) for x in v]
    return str(v) if isinstance(v, float) and not math.isfinite(v) else v


def _from_json_value(v):
    if isinstance(v, list):
        return tuple(_from_json_value(x) for x in v)
    return float(v) if v in ("inf", "-inf", "nan") else v


def config_to_dict(cfg) -> dict:
    """A nested config as a strict-JSON-able dict (`config_from_dict` inverts it)."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = config_to_dict(v) if dataclasses.is_dataclass(v) else json_value(v)
    return out


def config_from_dict(template, data: dict):
    """Rebuild a nested config from `config_to_dict` output (unknown keys are an error)."""
    updates: dict[tuple, Any] = {}

    def walk(obj, d, prefix):
        names = {f.name for f in dataclasses.fields(obj)}
        for k, v in d.items():
            if k not in names:
                raise ValueError(f"unknown config field {'.'.join(prefix + (k,))!r}")
            sub = getattr(obj, k)
            if dataclasses.is_dataclass(sub):
                walk(sub, v, prefix + (k,))
            else:
                updates[prefix + (k,)] = _from_json_value(v)

    walk(template, data, ())
    return apply_updates(template, updates)


def _kind_ok(value, default) -> bool:
    if isinstance(default, bool):
        return isinstance(value, bool)
    if isinstance(default, int):
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(default, float):
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if isinstance(default, tuple):
        return isinstance(value, tuple) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                for v in value)
    return isinstance(value, type(default))


def check_fields(cfg, template) -> None:
    """Raise ValueError naming the flag for a field of the wrong type, out of its bounds or not one of its choices
    (the checks the command line applies, for configs read from a file)."""
    defaults = {path: default for path, _, default in config_fields(template)}
    for path, f, value in config_fields(cfg):
        flag = "--" + f.name.replace("_", "-")
        meta = f.metadata
        if not _kind_ok(value, defaults[path]):
            raise ValueError(f"argument {flag}: expected a value like {defaults[path]!r}, got {value!r}")
        if meta.get("choices") and value not in meta["choices"]:
            raise ValueError(f"argument {flag}: must be one of {', '.join(meta['choices'])}, got {value!r}")
        numbers = value if isinstance(value, tuple) else (value,) if isinstance(value, (int, float)) else ()
        low, high = meta.get("low"), meta.get("high")
        for v in numbers:
            if isinstance(v, float) and math.isnan(v) or (low is not None and v < low) \
                    or (high is not None and v > high):
                bounds = " and ".join(x for x in (f">= {low:g}" if low is not None else "",
                                                  f"<= {high:g}" if high is not None else "") if x)
                raise ValueError(f"argument {flag}: must be {bounds or 'a number'}, got {v!r}")
