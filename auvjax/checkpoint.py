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

from auvjax import entry, files, threefry
from auvjax.config import check_fields, config_from_dict, config_to_dict
from auvjax.td3 import policy_apply
from auvjax.trainer import TrainConfig

CHECKPOINT = "checkpoint.msgpack"
CONFIG = "config.json"
RUN = "run.json"
MAGIC = b"AUVJAX-CHECKPOINT 1\n"  # then the payload's sha256 in hex and a newline, then the msgpack payload


def save_config(directory: Path, cfg, seed: int | None = None, include_buffer: bool = True) -> None:
    """Write `config.json` (only when its content changes) and, given `seed`, `run.json` (the seed and whether the
    checkpoints hold the replay buffer), atomically."""
    config_text = files.dumps(config_to_dict(cfg)) + "\n"
    config_path = Path(directory) / CONFIG
    if not config_path.exists() or config_path.read_text(errors="replace") != config_text:
        files.write_text(config_path, config_text)
    if seed is not None:
        files.write_json(Path(directory) / RUN, {"seed": int(seed), "save_buffer": bool(include_buffer)})


def save(directory: Path, state, cfg, include_buffer: bool = True, seed: int | None = None) -> Path:
    """Write `config.json`, the checksummed train state (buffer contents optional) and, given `seed`, `run.json`.

    Every file goes through a temporary file, fsync and rename (`auvjax.files`): a crash at any moment leaves the
    previous complete checkpoint or the new one.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)  # callers prove --out writable up front (files.ensure_dir)
    save_config(directory, cfg, seed, include_buffer)
    if not include_buffer:
        state = state.replace(buffer=None)
    state = jax.device_get(threefry.keys_as_data(state))
    payload = serialization.to_bytes(serialization.to_state_dict(state))
    files.write_bytes(directory / CHECKPOINT, MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)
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
        thread = threading.Thread(target=self._write, args=(directory, host, cfg),
                                  kwargs={"include_buffer": include_buffer, "seed": seed}, daemon=True)
        with entry.stops_held():  # a stop lands once the thread runs and is tracked, so `join` waits for its write
            thread.start()
            self._thread = thread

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


def _check_finite(raw, path: str, where=()) -> None:
    """Raise FileFormatError at the first floating leaf of `raw` (a state dict) that holds NaN or Inf."""
    if isinstance(raw, dict):
        for k, v in raw.items():
            _check_finite(v, path, where + (str(k),))
        return
    if raw is not None and np.issubdtype(np.asarray(raw).dtype, np.floating) and not np.all(np.isfinite(raw)):
        raise files.FileFormatError(f"{path}: {'/'.join(where)} holds non-finite values (NaN or Inf)")


def _check_counters(raw: dict, cfg: TrainConfig, path: str) -> None:
    """Raise FileFormatError unless the step counters and the buffer's pointer lie where `cfg` lets them."""
    buf = raw.get("buffer")
    scalar = lambda v: isinstance(v, (int, np.integer, np.ndarray)) and np.ndim(v) == 0
    if not scalar(raw.get("step")) or not (buf is None or isinstance(buf, dict) and scalar(buf.get("ptr"))
                                           and scalar(buf.get("size"))):
        raise files.FileFormatError(f"{path} does not match this config (at step or buffer)")
    step, total, per_chunk = int(raw["step"]), cfg.total_steps, cfg.chunk_steps
    if not (0 <= step <= total and step % per_chunk == 0):
        raise files.FileFormatError(f"{path}: step is {step}, expected a multiple of {per_chunk} (a chunk's vector "
                                    f"steps) from 0 to {total}")
    updates, most = int(raw["agent"]["step"]), max(0, step - cfg.warmup_steps) * cfg.updates_per_step
    if not 0 <= updates <= most:
        raise files.FileFormatError(f"{path}: agent/step is {updates}, expected 0 to {most} TD3 updates after "
                                    f"{step} vector steps")
    if buf is not None:
        ptr, size, cap = int(buf["ptr"]), int(buf["size"]), cfg.buffer_size
        if not (0 <= ptr < cap and 0 <= size <= cap):
            raise files.FileFormatError(f"{path}: buffer/ptr {ptr} and buffer/size {size} must lie in [0, {cap}) "
                                        f"and [0, {cap}] (--buffer-size {cap})")


def _matched(directory: Path, template_state, cfg: TrainConfig | None = None, whole: bool = True) -> dict:
    """The one check of a checkpoint, shared by `--resume`, `restore` and `load_policy` (evaluate): its checksum,
    the keys, shapes and dtypes of `template_state` (concrete or abstract; of its agent alone when not `whole`: a
    policy is read from checkpoints whose environment state is of an older layout), finite agent parameters and
    counters within `cfg` (else the folder's config.json). Returns the raw state dict; a saved state without its
    replay buffer (--no-save-buffer, a sweep's best/) gets an empty one. Anything else is a one-line
    `FileFormatError`."""
    directory = Path(directory)
    path = directory / CHECKPOINT
    raw = read_state_dict(path)
    cfg = load_config(directory, TrainConfig()) if cfg is None else cfg
    template = serialization.to_state_dict(threefry.keys_as_data(template_state))
    saved_buffer = raw.get("buffer")
    if not whole:
        _check_like(template["agent"], raw.get("agent"), str(path), ("agent",))
    else:
        raw["buffer"] = None  # checked on its own below, or filled in empty
        _check_like({**template, "buffer": None}, raw, str(path))
        if saved_buffer is None:
            raw["buffer"] = jax.tree.map(lambda s: np.zeros(np.shape(s), s.dtype), template["buffer"])
        else:
            _check_like(template["buffer"], saved_buffer, str(path), ("buffer",))
            raw["buffer"] = saved_buffer
    _check_finite(raw["agent"], str(path), ("agent",))
    _check_counters({**raw, "buffer": saved_buffer}, cfg, str(path))
    return raw


def check_config(cfg: TrainConfig, path) -> None:
    """Raise a one-line `FileFormatError` naming the file and the flag unless a saved config passes the checks the
    command line gives a fresh run (bounds, choices, the fields that must fit together)."""
    from auvjax.rollout import validate as validate_sim  # lazily: `python -m auvjax.rollout` imports this first
    from auvjax.trainer import validate as validate_train

    try:
        check_fields(cfg, TrainConfig())
        validate_train(cfg)
        validate_sim(cfg.env.sim)
    except ValueError as err:  # cli.UsageError is a ValueError
        raise files.FileFormatError(f"{path}: {err}") from None


class Run(NamedTuple):
    """A checked run folder: its config, seed, whether checkpoints hold the buffer, the raw checkpoint (None for
    a run stopped before its first checkpoint)."""

    config: TrainConfig
    seed: int
    save_buffer: bool
    raw: dict


def check_run(directory: Path, whole: bool = True) -> Run:
    """Check a run folder the one way every reader does (train --resume, evaluate, load_policy): config.json
    passes the command line's checks, run.json holds a seed, and the checkpoint fits the config's state (shapes
    only, through `jax.eval_shape`: nothing compiles) when there is one, whole or (not `whole`) its agent.
    Anything wrong is a one-line `FileFormatError`."""
    from auvjax.trainer import state_shapes

    directory = Path(directory)
    if not (directory / CHECKPOINT).exists() and not (directory / CONFIG).exists():
        raise files.FileFormatError(f"no {CHECKPOINT} in {directory}")
    cfg = load_config(directory, TrainConfig())
    check_config(cfg, directory / CONFIG)
    meta = load_run(directory)
    if not (directory / CHECKPOINT).exists():  # a run stopped before its first checkpoint
        return Run(cfg, meta["seed"], meta["save_buffer"], None)
    return Run(cfg, meta["seed"], meta["save_buffer"], _matched(directory, state_shapes(cfg), cfg, whole))


def check_restorable(directory: Path, template_state) -> None:
    """Raise a one-line `FileFormatError` unless `restore(directory, template_state)` would succeed; the template
    may be abstract (`jax.eval_shape` of the trainer's init), so this costs no compilation."""
    _matched(directory, template_state)


def restore(directory: Path, template_state):
    """Load the saved train state into the structure of `template_state` (an empty buffer if none was saved); a
    checkpoint of another shape, with non-finite parameters or counters out of range, or a corrupt one, is a
    one-line `FileFormatError`."""
    raw = _matched(directory, template_state)
    restored = serialization.from_state_dict(threefry.keys_as_data(template_state), raw)
    return threefry.data_as_keys(restored, template_state)


class Policy(NamedTuple):
    """A trained compensator: `act(obs) -> a in [-1, 1]^3`, `compensator(measurement) -> tau_extra`, its config."""

    config: Any
    actor_params: Any
    act: Callable
    compensator: Callable


def load_policy(path, memoryless: bool = False) -> Policy:
    """Load a trained compensator from a run folder (or its checkpoint file); `act` and `compensator` are jit-able.
    `memoryless`: a run whose actor sees a history of observations (obs_history > 1) is a one-line
    `FileFormatError`, for a tool that calls the compensator on one measurement at a time."""
    from auvjax.evaluation import compensator  # lazily: `python -m auvjax.rollout` imports this package first

    directory = Path(path)
    if directory.is_file():
        directory = directory.parent
    run = check_run(directory, whole=False)  # the policy's part, as --resume checks it
    if run.raw is None:
        raise files.FileFormatError(f"no {CHECKPOINT} in {directory}")
    cfg, actor_params = run.config, jax.tree.map(jnp.asarray, run.raw["agent"]["actor_params"])
    if memoryless:
        refuse_history(cfg.env, "this tool")
    return Policy(cfg, actor_params, lambda obs: policy_apply(cfg.td3, actor_params, obs),
                  compensator(cfg.env, cfg.td3, actor_params))


def refuse_history(env_cfg, tool: str) -> None:
    """Raise a one-line `FileFormatError` when the run's actor sees a history of observations (obs_history > 1),
    which `tool` cannot carry: it evaluates the actor on one sample's observation at a time."""
    if env_cfg.obs_history > 1:
        raise files.FileFormatError(f"the run's actor sees the last {env_cfg.obs_history} observations "
                                    f"(obs_history {env_cfg.obs_history}), a window {tool} cannot carry; use a run "
                                    "with obs_history 1")
