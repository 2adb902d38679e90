"""Checkpoints: the full train state (optionally without the replay buffer) and its config, and `load_policy`."""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import serialization

from auvjax.cli import apply_updates

CHECKPOINT = "checkpoint.msgpack"
CONFIG = "config.json"


def _json_value(v):
    """Strict-JSON form of a config value: tuples as lists, non-finite floats as the strings 'inf', '-inf', 'nan'."""
    if isinstance(v, tuple):
        return [_json_value(x) for x in v]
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
        out[f.name] = config_to_dict(v) if dataclasses.is_dataclass(v) else _json_value(v)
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


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _unkey(tree):
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def save(directory: Path, state, cfg, include_buffer: bool = True) -> Path:
    """Write `config.json` and the train state (buffer contents optional) to `directory`."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / CONFIG).write_text(json.dumps(config_to_dict(cfg), indent=2, allow_nan=False))
    state = jax.device_get(_unkey(state))
    if not include_buffer:
        state = state.replace(buffer=None)
    tmp = directory / (CHECKPOINT + ".tmp")
    tmp.write_bytes(serialization.to_bytes(serialization.to_state_dict(state)))
    tmp.replace(directory / CHECKPOINT)
    return directory / CHECKPOINT


def load_config(directory: Path, template):
    """The config saved in `directory`."""
    return config_from_dict(template, json.loads((Path(directory) / CONFIG).read_text()))


def restore(directory: Path, template_state):
    """Load the saved train state into the structure of `template_state` (keeps the template's buffer if none was saved)."""
    raw = serialization.msgpack_restore((Path(directory) / CHECKPOINT).read_bytes())
    template = _unkey(template_state)
    if raw.get("buffer") is None:
        raw["buffer"] = serialization.to_state_dict(template.buffer)
    restored = serialization.from_state_dict(template, raw)
    return jax.tree.map(lambda t, r: jax.random.wrap_key_data(r) if _is_key(t) else jnp.asarray(r), template_state,
                        restored)


class Policy(NamedTuple):
    """A trained compensator: `act(obs) -> a in [-1, 1]^3`, `compensator(measurement) -> tau_extra`, its config."""

    config: Any
    actor_params: Any
    act: Callable
    compensator: Callable


def load_policy(path) -> Policy:
    """Load a trained compensator from a run folder (or its checkpoint file); `act` and `compensator` are jit-able."""
    from auvjax.evaluation import compensator
    from auvjax.td3 import policy_apply
    from auvjax.trainer import TrainConfig

    directory = Path(path)
    if directory.is_file():
        directory = directory.parent
    cfg = load_config(directory, TrainConfig())
    raw = serialization.msgpack_restore((directory / CHECKPOINT).read_bytes())
    actor_params = jax.tree.map(jnp.asarray, raw["agent"]["actor_params"])
    return Policy(cfg, actor_params, lambda obs: policy_apply(cfg.td3, actor_params, obs),
                  compensator(cfg.env, cfg.td3, actor_params))
