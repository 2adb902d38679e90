"""Checkpoints: the full train state (optionally without the replay buffer) and its config, and `load_policy`."""
from __future__ import annotations

import hashlib
import threading
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from auvjax import files, threefry
from auvjax.config import config_from_dict, config_to_dict
from auvjax.td3 import policy_apply
from auvjax.trainer import TrainConfig

CHECKPOINT = "checkpoint.msgpack"
CONFIG = "config.json"
RUN = "run.json"
MAGIC = b"AUVJAX-CHECKPOINT 1\n"  # then the payload's sha256 in hex and a newline, then the msgpack payload


def save(directory: Path, state, cfg, include_buffer: bool = True, seed: int | None = None) -> Path:
    """Write `config.json`, the checksummed train state (buffer contents optional) and, given `seed`, `run.json`.

    Every file goes through a temporary file, fsync and rename (`auvjax.files`): a crash at any moment leaves the
    previous complete checkpoint or the new one. `config.json` is rewritten only when its content changes.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)  # callers prove --out writable up front (files.ensure_dir)
    config_text = files.dumps(config_to_dict(cfg)) + "\n"
    config_path = directory / CONFIG
    if not config_path.exists() or config_path.read_text(errors="replace") != config_text:
        files.write_text(config_path, config_text)
    if not include_buffer:
        state = state.replace(buffer=None)
    state = jax.device_get(threefry.keys_as_data(state))
    payload = serialization.to_bytes(serialization.to_state_dict(state))
    files.write_bytes(directory / CHECKPOINT, MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)
    if seed is not None:
        files.write_json(directory / RUN, {"seed": int(seed), "save_buffer": bool(include_buffer)})
    return directory / CHECKPOINT


def host_copy(state, include_buffer: bool = True):
    """The train state as host numpy arrays that own their memory (PRNG keys as raw data; the buffer optional):
    safe to write while the device buffers are donated to the next chunk."""
    if not include_buffer:
        state = state.replace(buffer=None)
    return jax.tree.map(np.array, jax.device_get(threefry.keys_as_data(state)))


class BackgroundSaver:
    """Writes checkpoints (`save`) in a background thread, one at a time, so writing the replay buffer overlaps the
    next chunk's computation. A write still in progress when the process dies leaves the previous checkpoint."""

    def __init__(self):
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def _write(self, *args, **kwargs) -> None:
        try:
            save(*args, **kwargs)
        except BaseException as err:  # noqa: BLE001 - re-raised in the caller's thread by `wait`
            self._error = err

    def save(self, directory: Path, state, cfg, include_buffer: bool = True, seed: int | None = None) -> None:
        """Wait for the previous write, take a host copy of `state`, and write it in the background."""
        self.wait()
        host = host_copy(state, include_buffer)
        self._thread = threading.Thread(target=self._write, args=(directory, host, cfg),
                                        kwargs={"include_buffer": include_buffer, "seed": seed}, daemon=True)
        self._thread.start()

    def join(self) -> None:
        """Block until the last write has finished (or failed), without raising its error."""
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def wait(self) -> None:
        """Block until the last write is on disk; re-raise its error, if any."""
        self.join()
        if self._error is not None:
            err, self._error = self._error, None
            raise err


def read_state_dict(path: Path) -> dict:
    """The raw state dict of a checkpoint file, its checksum verified; `FileFormatError` (one line) otherwise."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise files.FileFormatError(f"{path} does not exist") from None
    except OSError as err:
        raise files.FileFormatError(f"{path} cannot be read: {err.strerror}") from None
    if not data:
        raise files.FileFormatError(f"{path} is empty")
    if not data.startswith(MAGIC):
        raise files.FileFormatError(f"{path} is not an auvjax checkpoint (bad header)")
    digest, _, payload = data[len(MAGIC):].partition(b"\n")
    if hashlib.sha256(payload).hexdigest().encode() != digest:
        raise files.FileFormatError(f"{path} is corrupt or truncated (checksum mismatch)")
    try:
        raw = serialization.msgpack_restore(payload)
    except Exception as err:  # noqa: BLE001 - msgpack raises several types
        raise files.FileFormatError(f"{path} cannot be decoded ({type(err).__name__})") from None
    if not isinstance(raw, dict):
        raise files.FileFormatError(f"{path} does not hold a train state")
    return raw


def load_config(directory: Path, template):
    """The config saved in `directory` (`FileFormatError` for a missing, malformed or foreign config.json)."""
    path = Path(directory) / CONFIG
    data = files.read_json(path)
    if not isinstance(data, dict):
        raise files.FileFormatError(f"{path} does not hold a config object")
    try:
        return config_from_dict(template, data)
    except (ValueError, TypeError, AttributeError) as err:
        raise files.FileFormatError(f"{path}: {err}") from None


def load_run(directory: Path) -> dict:
    """`run.json` of a run folder: its seed and whether checkpoints hold the replay buffer."""
    path = Path(directory) / RUN
    meta = files.read_json(path)
    if not (isinstance(meta, dict) and isinstance(meta.get("seed"), int) and not isinstance(meta["seed"], bool)
            and isinstance(meta.get("save_buffer"), bool)):
        raise files.FileFormatError(f"{path} must hold an integer 'seed' and a boolean 'save_buffer'")
    return meta


def _check_like(template, raw, path: str, where=()) -> None:
    """Raise FileFormatError unless `raw` has the keys, shapes and dtypes of the state dict `template`. An optional
    field the template has off (None) and `raw` lacks (a checkpoint older than the field) is filled in as None."""
    if isinstance(template, dict):
        if isinstance(raw, dict):
            raw.update({k: None for k in template if k not in raw and template[k] is None})
        if not isinstance(raw, dict) or set(raw) != set(template):
            raise files.FileFormatError(f"{path} does not match this config (at {'/'.join(where) or 'top'})")
        for k in template:
            _check_like(template[k], raw[k], path, where + (str(k),))
        return
    if template is None or raw is None:  # an optional field that is off (None) must be off in both
        if (template is None) != (raw is None):
            raise files.FileFormatError(f"{path} does not match this config (at {'/'.join(where)})")
        return
    r = np.asarray(raw)
    shape, dtype = tuple(np.shape(template)), np.dtype(template.dtype)
    if r.shape != shape or r.dtype != dtype:
        raise files.FileFormatError(f"{path} does not match this config: {'/'.join(where)} is {r.dtype}{list(r.shape)}, "
                                    f"expected {dtype}{list(shape)}")


def _matched(directory: Path, template_state) -> dict:
    """The checkpoint's raw state dict, checked leaf by leaf against `template_state` (concrete or abstract)."""
    path = Path(directory) / CHECKPOINT
    raw = read_state_dict(path)
    template = serialization.to_state_dict(threefry.keys_as_data(template_state))
    if raw.get("buffer") is None:
        raw["buffer"] = jax.device_get(template["buffer"])
    _check_like(template, raw, str(path))
    return raw


def check_restorable(directory: Path, template_state) -> None:
    """Raise a one-line `FileFormatError` unless `restore(directory, template_state)` would succeed; the template
    may be abstract (`jax.eval_shape` of the trainer's init), so this costs no compilation."""
    _matched(directory, template_state)


def restore(directory: Path, template_state):
    """Load the saved train state into the structure of `template_state` (keeps the template's buffer if none was
    saved); a checkpoint of another shape, or a corrupt one, is a one-line `FileFormatError`."""
    raw = _matched(directory, template_state)
    restored = serialization.from_state_dict(threefry.keys_as_data(template_state), raw)
    return threefry.data_as_keys(restored, template_state)


class Policy(NamedTuple):
    """A trained compensator: `act(obs) -> a in [-1, 1]^3`, `compensator(measurement) -> tau_extra`, its config."""

    config: Any
    actor_params: Any
    act: Callable
    compensator: Callable


def load_policy(path) -> Policy:
    """Load a trained compensator from a run folder (or its checkpoint file); `act` and `compensator` are jit-able."""
    from auvjax.evaluation import compensator  # lazily: `python -m auvjax.rollout` imports this package first

    directory = Path(path)
    if directory.is_file():
        directory = directory.parent
    cfg = load_config(directory, TrainConfig())
    raw = read_state_dict(directory / CHECKPOINT)
    actor_params = jax.tree.map(jnp.asarray, raw["agent"]["actor_params"])
    return Policy(cfg, actor_params, lambda obs: policy_apply(cfg.td3, actor_params, obs),
                  compensator(cfg.env, cfg.td3, actor_params))
