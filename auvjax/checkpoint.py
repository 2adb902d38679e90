"""Checkpoints: the full train state (optionally without the replay buffer) and its config, and `load_policy`."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import serialization

from auvjax.config import config_from_dict, config_to_dict

CHECKPOINT = "checkpoint.msgpack"
CONFIG = "config.json"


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
