"""Run folders survive crashes: interrupted runs resume bit for bit, broken files are one line, folders are locked.

Each test names the one-line mistake it exists to catch.
"""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from auvjax import checkpoint, files, train
from auvjax.train import run

pytestmark = pytest.mark.usefixtures("no_figures")


class Interrupted(Exception):
    """Stands in for a kill between chunks."""


def _cli(*args, cwd, env=None):
    return subprocess.run([sys.executable, "-m", "auvjax.train", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300, env=env)


def _parse(*args, capsys):
    """`python -m auvjax.train` up to its checks, in this process (where every refusal is made, before any work)."""
    with pytest.raises(SystemExit) as stop:
        train.parse(list(args))
    return subprocess.CompletedProcess(args, stop.value.code, "", capsys.readouterr().err)


def _one_line(done, *words):
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def _chunks(directory):
    return [row["chunk"] for row in files.read_jsonl(directory / train.METRICS)]


def _strip_times(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


@pytest.fixture(scope="module")
def uninterrupted(tiny_cfg, tmp_path_factory):
    """A tiny run with the default flags, never interrupted."""
    out = tmp_path_factory.mktemp("whole")
    run(tiny_cfg, out, seed=3, progress=False)
    return out


def _same_run(a, b):
    """The final checkpoints are byte-identical and the logs agree (bar wall times)."""
    assert (a / checkpoint.CHECKPOINT).read_bytes() == (b / checkpoint.CHECKPOINT).read_bytes()
    assert _strip_times(files.read_jsonl(a / train.METRICS)) == _strip_times(files.read_jsonl(b / train.METRICS))
    assert files.read_json(a / train.EVAL)["LRL"] == files.read_json(b / train.EVAL)["LRL"]


def test_interrupted_after_a_chunk_resumes_bit_for_bit(tiny_cfg, uninterrupted, tmp_path, monkeypatch):
    """Kill after chunk 0's checkpoint, resume, compare with the uninterrupted run (default flags).

    Catches a resume that restores nothing (checkpoint.restore skipped), a replay buffer left out of the
    checkpoints by default, and a resume that re-seeds instead of restoring the RNG key.
    """
    def stop(self, metrics):
        raise Interrupted

    with monkeypatch.context() as m:
        m.setattr(train.Progress, "update", stop)
        with pytest.raises(Interrupted):
            run(tiny_cfg, tmp_path, seed=3, progress=False)
    assert _chunks(tmp_path) == [0] and not (tmp_path / train.EVAL).exists()
    assert checkpoint.load_run(tmp_path) == {"seed": 3, "save_buffer": True}
    first_line = (tmp_path / train.METRICS).read_text()
    run(tiny_cfg, tmp_path, seed=3, resume=True, progress=False)
    assert (tmp_path / train.METRICS).read_text().startswith(first_line)  # chunk 0 was continued, not redone
    _same_run(tmp_path, uninterrupted)


def test_kill_between_log_and_checkpoint_leaves_no_duplicate_line(tiny_cfg, uninterrupted, tmp_path, monkeypatch):
    """Chunk 1 is logged, then the process dies before its checkpoint: the resume drops that line and redoes it.

    Catches a resume that appends to the log without truncating it to the checkpoint (chunk 1 twice).
    """
    real_save, calls = checkpoint.save, []

    def save_then_die(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise Interrupted
        return real_save(*args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(checkpoint, "save", save_then_die)
        with pytest.raises(Interrupted):
            run(tiny_cfg, tmp_path, seed=3, progress=False)
    assert _chunks(tmp_path) == [0, 1]
    run(tiny_cfg, tmp_path, seed=3, resume=True, progress=False)
    assert _chunks(tmp_path) == [0, 1]
    _same_run(tmp_path, uninterrupted)


@pytest.mark.slow
def test_the_cli_resumes_a_finished_run_to_the_same_result(uninterrupted, tmp_path):
    """`--resume` through the command line (its checks on the abstract state included) on a finished run evaluates
    it again, identically. Catches a resume path that only works in-process."""
    d = _copy_run(uninterrupted, tmp_path / "run")
    done = _cli("--resume", str(d), "--no-progress", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert files.read_json(d / train.EVAL)["LRL"] == files.read_json(uninterrupted / train.EVAL)["LRL"]


def _copy_run(src, dst):
    dst.mkdir()
    for name in (checkpoint.CONFIG, checkpoint.CHECKPOINT, checkpoint.RUN, train.METRICS):
        (dst / name).write_bytes((src / name).read_bytes())
    return dst


def _flip_byte(path, at):
    data = bytearray(path.read_bytes())
    data[at] ^= 0x40
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("damage, words", [
    (lambda d: _flip_byte(d / checkpoint.CHECKPOINT, -100), ["checksum"]),
    (lambda d: (d / checkpoint.CHECKPOINT).write_bytes((d / checkpoint.CHECKPOINT).read_bytes()[:5000]),
     ["checksum"]),
    (lambda d: (d / checkpoint.CHECKPOINT).write_bytes(b""), ["empty"]),
    (lambda d: (d / checkpoint.CHECKPOINT).write_bytes(b"\x93junk"), ["not an auvjax checkpoint"]),
    (lambda d: (d / checkpoint.CONFIG).write_text(""), ["empty"]),
    (lambda d: (d / checkpoint.CONFIG).write_text('{"td3": {"gamma": NaN}}'), ["strict JSON"]),
    (lambda d: (d / checkpoint.CONFIG).write_bytes(b"\xff\xfe{"), ["UTF-8"]),
    (lambda d: (d / checkpoint.CONFIG).write_text('{"nope": 1}'), ["unknown config field"]),
    (lambda d: (d / checkpoint.CONFIG).write_text(
        (d / checkpoint.CONFIG).read_text().replace('"gamma": 0.99', '"gamma": 5.0')), ["--gamma", "config.json"]),
    (lambda d: (d / checkpoint.RUN).write_text('{"seed": "x"}'), ["seed"]),
])
def test_a_broken_run_folder_is_one_line_and_exit_2(uninterrupted, tmp_path, capsys, damage, words):
    """A corrupt, truncated, empty or foreign checkpoint or config, or a config with an out-of-range value, is one
    line and exit 2 before any training. Catches a checksum that is stored but never checked, and a resume that
    skips the validation a fresh run gets (gamma 5.0 trained with)."""
    d = _copy_run(uninterrupted, tmp_path / "run")
    damage(d)
    _one_line(_parse("--resume", str(d), "--no-progress", capsys=capsys), "--resume", *words)


def test_a_checkpoint_of_another_config_is_refused(uninterrupted, tmp_path, capsys):
    """A checkpoint whose shapes do not fit the config (here: other hidden widths) is one line, not a traceback
    or a silent restore into the wrong structure."""
    d = _copy_run(uninterrupted, tmp_path / "run")
    cfg = json.loads((d / checkpoint.CONFIG).read_text())
    cfg["td3"]["actor_hidden"] = [8, 8]
    (d / checkpoint.CONFIG).write_text(json.dumps(cfg))
    _one_line(_parse("--resume", str(d), "--no-progress", capsys=capsys), "--resume", "does not match")


@pytest.mark.slow
def test_an_existing_run_is_refused_and_a_locked_folder_too(uninterrupted, tmp_path):
    """--out on a finished run is refused unless --overwrite; a folder in use by another process is refused at once.

    Catches the silent overwrite of a run and two runs interleaving in one folder.
    """
    d = _copy_run(uninterrupted, tmp_path / "run")
    _one_line(_cli("--preset", "tiny", "--out", str(d), cwd=tmp_path), "--out", "already holds a run")
    with files.RunLock(d):
        _one_line(_cli("--resume", str(d), "--no-progress", cwd=tmp_path), "--resume", "in use")
        _one_line(_cli("--preset", "tiny", "--out", str(d), "--overwrite", "--no-progress", cwd=tmp_path),
                  "--out", "in use")


def test_sizing_json_is_written_only_under_the_lock(tmp_path):
    """A run refused because its folder is in use leaves that run's sizing.json alone, and a fresh run writes its
    own (or removes an overwritten one's). Catches sizing.json written before the run lock is taken."""
    from auvjax.presets import preset_config

    (tmp_path / train.SIZING).write_text('{"owner": "the running one"}')
    with files.RunLock(tmp_path):
        with pytest.raises(files.OutputError, match="in use"):
            run(preset_config("tiny"), tmp_path, 0, progress=False, sizing={"owner": "the refused one"})
    assert json.loads((tmp_path / train.SIZING).read_text()) == {"owner": "the running one"}


@pytest.mark.parametrize("args, words", [
    (["--preset", "tiny", "--out", ""], ["--out", "empty"]),
    (["--resume", ""], ["--resume", "empty"]),
    (["--preset", "tiny", "--eval-horizon", "0.05"], ["--eval-horizon", "--dt"]),
    (["--preset", "tiny", "--actor-hidden", ""], ["--actor-hidden"]),
    (["--preset", "tiny", "--critic-hidden", ","], ["--critic-hidden"]),
])
def test_nonsense_is_refused(args, words, tmp_path, capsys, monkeypatch):
    """Inputs that used to be accepted silently: empty paths, an evaluation of 0 steps, a linear actor."""
    monkeypatch.chdir(tmp_path)
    _one_line(_parse(*args, capsys=capsys), *words)


@pytest.mark.parametrize("extra", [["--seed", "4"], ["--out", "elsewhere"], ["--gamma", "0.9"], ["--preset", "paper"]])
def test_flags_given_with_resume_are_refused(uninterrupted, capsys, extra):
    """--seed, --out, --preset or a config flag given with --resume would be ignored: refuse them by name."""
    _one_line(_parse("--resume", str(uninterrupted), *extra, capsys=capsys), "--resume", extra[0])


@pytest.mark.parametrize("where", ["file", "under-file", "read-only"])
def test_unwritable_out_is_one_line_before_any_work(tmp_path, capsys, where):
    """An --out that is a file, lies under a file, or is read-only fails at once, naming --out."""
    if where == "read-only" and os.geteuid() == 0:
        pytest.skip("root ignores folder permissions")
    target = {"file": tmp_path / "f", "under-file": tmp_path / "f" / "run", "read-only": tmp_path / "ro" / "run"}
    (tmp_path / "f").write_text("x")
    (tmp_path / "ro").mkdir(mode=0o500)
    _one_line(_parse("--preset", "tiny", "--out", str(target[where]), capsys=capsys), "--out")


def test_the_chunk_keeps_its_dtypes_with_x64_enabled(tiny_cfg):
    """With 64-bit types on, a float32 trainer's chunk traces: its scan carry keeps its dtypes (catches the warm-up
    noise drawn untyped, float64 under x64, which the carry refuses)."""
    import jax

    from auvjax.streams import stream_key
    from auvjax.trainer import make_trainer

    with jax.enable_x64(True):
        trainer = make_trainer(tiny_cfg)
        state = jax.eval_shape(trainer.init, stream_key(3, "train"), tiny_cfg)
        after, _ = jax.eval_shape(trainer.chunk, state, tiny_cfg)
    assert after.obs.dtype == state.obs.dtype == np.dtype("float32")


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_training_with_x64_enabled(tmp_path, dtype):
    """JAX_ENABLE_X64=1 trains and evaluates with either simulation dtype: the scan carry keeps its dtypes (the
    warm-up noise used to be drawn untyped, float64 under x64) and the buffer holds transitions of that dtype."""
    env = {**os.environ, "JAX_ENABLE_X64": "1"}
    done = _cli("--preset", "tiny", "--dtype", dtype, "--out", str(tmp_path / "run"), "--no-progress",
                cwd=tmp_path, env=env)
    assert done.returncode == 0, done.stderr
    raw = checkpoint.read_state_dict(tmp_path / "run" / checkpoint.CHECKPOINT)
    assert raw["buffer"]["obs"].dtype == np.dtype(dtype)
    result = files.read_json(tmp_path / "run" / train.EVAL)
    assert all(v is not None and np.isfinite(v) for v in result["LRL"]["mse"].values())


def test_a_checkpoint_older_than_an_optional_field_restores(uninterrupted, tmp_path):
    """A checkpoint written before an optional field existed (here: the measurement's disturbance estimate d_hat,
    off in this config) restores to the same state; a missing field that is ON in the config is still refused.
    Fails if every missing key is accepted (a silent restore with holes) or none is (old runs could not resume)."""
    import hashlib

    import jax
    from flax import serialization

    from auvjax.programs import cached_jit
    from auvjax.streams import stream_key
    from auvjax.trainer import TrainConfig, make_trainer

    d = _copy_run(uninterrupted, tmp_path / "run")
    path = d / checkpoint.CHECKPOINT
    raw = checkpoint.read_state_dict(path)
    assert "d_hat" in raw["env"]["meas"] and raw["env"]["meas"]["d_hat"] is None
    del raw["env"]["meas"]["d_hat"]
    payload = serialization.msgpack_serialize(raw)
    path.write_bytes(checkpoint.MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)
    cfg = checkpoint.load_config(d, TrainConfig())
    template = cached_jit(make_trainer(cfg).init)(stream_key(3, "train"), cfg)
    restored = checkpoint.restore(d, template)
    original = checkpoint.restore(uninterrupted, template)
    assert int(restored.step) == int(original.step) > 0
    np.testing.assert_array_equal(np.asarray(restored.obs), np.asarray(original.obs))
    del raw["env"]["meas"]["nu"]  # a field every config has
    payload = serialization.msgpack_serialize(raw)
    path.write_bytes(checkpoint.MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)
    with pytest.raises(files.FileFormatError, match="does not match"):
        checkpoint.restore(d, template)


def test_restore_gives_the_key_its_implementation(uninterrupted):
    """The restored train state's key is of the template's threefry implementation (the unrolled one by default),
    with the saved data, from a concrete or an abstract template (catches a restore that makes JAX's default keys:
    the chunk would retrace for them and run the slower rolled loop, silently)."""
    import jax

    from auvjax.programs import cached_jit
    from auvjax.streams import stream_key
    from auvjax.trainer import TrainConfig, make_trainer

    cfg = checkpoint.load_config(uninterrupted, TrainConfig())
    init = make_trainer(cfg).init
    saved = checkpoint.read_state_dict(uninterrupted / checkpoint.CHECKPOINT)["key"]
    for template in (cached_jit(init)(stream_key(3, "train"), cfg), jax.eval_shape(init, stream_key(3, "train"), cfg)):
        restored = checkpoint.restore(uninterrupted, template)
        assert restored.key.dtype == template.key.dtype and "fry_u" in str(template.key.dtype)
        np.testing.assert_array_equal(np.asarray(jax.random.key_data(restored.key)), np.asarray(saved))


def test_evaluate_repeats_eval_json_on_test_and_differs_on_validation(uninterrupted, tmp_path, capsys):
    """`python -m auvjax.evaluate`: on the test stream it reproduces the run's eval.json (fails if it draws another
    seed's or stream's scenarios, or evaluates other parameters than the checkpoint's); on validation the scenarios
    differ; a folder without a run is one line and exit code 2."""
    from auvjax import evaluate

    out = {}
    for stream in ("test", "validation"):
        assert evaluate.main([str(uninterrupted), "--stream", stream, "--json", str(tmp_path / f"{stream}.json")]) == 0
        out[stream] = files.read_json(tmp_path / f"{stream}.json")
    written = files.read_json(uninterrupted / train.EVAL)
    for block in ("L", "LRL", "oracle", "paired"):
        assert out["test"][block] == written[block], block
    assert out["test"]["seed"] == 3 and out["validation"]["stream"] == "validation"
    assert out["validation"]["L"]["mse"] != written["L"]["mse"]
    assert "validation stream of seed 3" in capsys.readouterr().out
    with pytest.raises(SystemExit) as stop:
        evaluate.main([str(tmp_path)])
    assert stop.value.code == 2


# --- second pass (issue 36): runs without their buffer, signals, runs stopped early, one checkpoint check ---------

def _rewrite(path, raw):
    """Write the state dict `raw` as a checkpoint with a valid checksum (a hand edit that the checksum cannot see)."""
    import hashlib

    from flax import serialization

    payload = serialization.msgpack_serialize(raw)
    path.write_bytes(checkpoint.MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)


def _stop_after_first_chunk(cfg, out, monkeypatch, **kwargs):
    def stop(self, metrics):
        raise Interrupted

    with monkeypatch.context() as m:
        m.setattr(train.Progress, "update", stop)
        with pytest.raises(Interrupted):
            run(cfg, out, seed=3, progress=False, **kwargs)


def test_a_run_without_its_buffer_resumes_with_a_warning(tiny_cfg, tmp_path, monkeypatch, capsys):
    """A --no-save-buffer run stopped after chunk 0 passes the command line's check and resumes to the end, from
    an empty buffer, with the warning that it is not exact. Catches a check that requires the buffer a checkpoint
    left out on purpose (every such run, and a sweep's best/, used to be refused)."""
    _stop_after_first_chunk(tiny_cfg, tmp_path, monkeypatch, save_buffer=False)
    assert checkpoint.read_state_dict(tmp_path / checkpoint.CHECKPOINT)["buffer"] is None
    assert checkpoint.check_run(tmp_path).save_buffer is False  # what `--resume` checks first
    cfg, args = train.parse(["--resume", str(tmp_path)])
    capsys.readouterr()
    run(cfg, tmp_path, seed=3, resume=True, progress=False)
    assert "NOT identical" in capsys.readouterr().err
    assert _chunks(tmp_path) == [0, 1] and (tmp_path / train.EVAL).exists()


def test_a_run_stopped_before_its_first_checkpoint_resumes_or_restarts(tiny_cfg, uninterrupted, tmp_path,
                                                                       monkeypatch):
    """A run stopped before its first checkpoint has its config and seed on disk: `--resume` trains it from the
    start (to the uninterrupted result) and a fresh run may take the folder without --overwrite; a temporary file a
    killed write left behind is removed. Catches the loop of refusals (--resume: no checkpoint; --out: holds a run),
    a config written only with the first checkpoint, and stale temporaries kept for ever."""
    def no_checkpoint(self, *args, **kwargs):
        raise Interrupted

    with monkeypatch.context() as m:
        m.setattr(checkpoint.BackgroundSaver, "save", no_checkpoint)
        with pytest.raises(Interrupted):
            run(tiny_cfg, tmp_path, seed=3, progress=False)
    assert not (tmp_path / checkpoint.CHECKPOINT).exists()
    train.parse(["--preset", "tiny", "--out", str(tmp_path)])  # no "already holds a run"
    cfg, args = train.parse(["--resume", str(tmp_path)])
    assert args.seed == 3 and cfg == tiny_cfg
    stale = tmp_path / f".{checkpoint.CHECKPOINT}.x1y2z3.tmp"
    stale.write_bytes(b"half a checkpoint")
    run(cfg, tmp_path, seed=3, resume=True, progress=False)
    assert not stale.exists()
    _same_run(tmp_path, uninterrupted)


def test_the_last_line_says_what_was_kept(tmp_path):
    """The line a stopped or failed run ends with promises a checkpoint only when there is one (a disk that filled
    before the first checkpoint used to say 'the last complete checkpoint is kept')."""
    assert "nothing was saved" in train.continue_hint(tmp_path)
    (tmp_path / checkpoint.CONFIG).write_text("{}")
    (tmp_path / checkpoint.RUN).write_text("{}")
    assert "no checkpoint was written yet" in train.continue_hint(tmp_path)
    (tmp_path / checkpoint.CHECKPOINT).write_bytes(b"x")
    assert "last complete checkpoint is kept: continue with --resume" in train.continue_hint(tmp_path)


def _edit_leaf(key_path, change):
    def edit(d):
        raw = checkpoint.read_state_dict(d / checkpoint.CHECKPOINT)
        node = raw
        for k in key_path[:-1]:
            node = node[k]
        node[key_path[-1]] = change(node[key_path[-1]])
        _rewrite(d / checkpoint.CHECKPOINT, raw)
    return edit


def _change_first_matrix(tree, change):
    """`tree` (a state dict) with its first 2-D leaf replaced by `change(leaf)`; True once done."""
    for k, v in tree.items():
        if isinstance(v, dict):
            if _change_first_matrix(v, change):
                return True
        elif np.ndim(v) == 2:
            tree[k] = change(np.array(v))
            return True
    return False


def _edit_first_matrix(tree_key, change):
    def edit(d):
        raw = checkpoint.read_state_dict(d / checkpoint.CHECKPOINT)
        assert _change_first_matrix(raw["agent"][tree_key], change)
        _rewrite(d / checkpoint.CHECKPOINT, raw)
    return edit


def _with_nan(kernel):
    kernel[0, 0] = np.nan
    return kernel


def _other_widths(d):
    cfg = json.loads((d / checkpoint.CONFIG).read_text())
    cfg["td3"]["actor_hidden"] = [8, 8]
    (d / checkpoint.CONFIG).write_text(json.dumps(cfg))


@pytest.mark.parametrize("damage, words", [
    (_edit_first_matrix("actor_params", _with_nan), ["actor_params", "non-finite"]),
    (_edit_first_matrix("critic_params", _with_nan), ["critic_params", "non-finite"]),
    (_edit_leaf(("step",), lambda v: np.int32(-5)), ["step is -5"]),
    (_edit_leaf(("step",), lambda v: np.int32(10**6)), ["step is 1000000", "from 0 to 20"]),
    (_edit_leaf(("step",), lambda v: np.int32(15)), ["step is 15", "multiple of 10"]),
    (_edit_leaf(("agent", "step"), lambda v: np.int32(-1)), ["agent/step is -1"]),
    (_edit_leaf(("buffer", "ptr"), lambda v: np.int32(-7)), ["buffer/ptr -7"]),
    (_edit_leaf(("buffer", "size"), lambda v: np.int32(5000)), ["buffer/size 5000"]),
    (_edit_first_matrix("actor_params", lambda k: k.astype(np.float64)), ["float64", "expected float32"]),
    (_other_widths, ["does not match"]),
])
def test_evaluate_and_resume_refuse_the_same_checkpoints(uninterrupted, tmp_path, damage, words, capsys):
    """Hand-edited checkpoints with a valid checksum: NaN weights, counters the config does not allow, a float64
    leaf, another preset's shapes. `evaluate` and `--resume` refuse each in the same one line (exit 2); evaluate
    used to load them (or traceback inside flax). Catches a check missing from either reader, and each range."""
    from auvjax import evaluate

    d = _copy_run(uninterrupted, tmp_path / "run")
    damage(d)
    lines = {}
    for name, call in (("train", lambda: train.parse(["--resume", str(d)])),
                       ("evaluate", lambda: evaluate.main([str(d)]))):
        with pytest.raises(SystemExit) as stop:
            call()
        err = capsys.readouterr().err.strip().splitlines()
        assert stop.value.code == 2 and len(err) == 1, (name, err)
        lines[name] = err[0].split(": error: ", 1)[1].split(": ", 1)[1]  # after the program and the argument
        for w in words:
            assert w in lines[name], (name, lines[name])
    assert lines["train"] == lines["evaluate"]


def test_a_lock_that_is_a_folder_is_one_line(tmp_path, capsys):
    """A `.lock` that is a folder: one line saying so, not IsADirectoryError (the sweep) and not an advice to
    --resume that fails the same way (training)."""
    (tmp_path / files.LOCK).mkdir()
    with pytest.raises(files.OutputError, match="is a folder, not the lock file"):
        with files.RunLock(tmp_path):
            pass


def _signal_run(tmp_path, signum):
    import time

    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "auvjax.train", "--preset", "tiny", "--episodes", "4000",
                             "--num-chunks", "400", "--out", str(out), "--no-progress"], cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    while proc.poll() is None and not (out / checkpoint.CHECKPOINT).exists():
        time.sleep(0.05)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=120)
    return out, proc.returncode, err


@pytest.mark.parametrize("name, code", [("SIGINT", 130), pytest.param("SIGTERM", 143, marks=pytest.mark.slow)])
def test_a_signal_ends_in_one_line_with_the_checkpoint_complete(tmp_path, name, code):
    """Ctrl-C (SIGINT) and SIGTERM end with exit 130 / 143 and one last line naming `--resume DIR`, no
    KeyboardInterrupt traceback, and a checkpoint that passes the resume check. Catches the signals left to
    Python's defaults (a 30-line traceback for SIGINT, a silent death for SIGTERM)."""
    import signal

    out, rc, err = _signal_run(tmp_path, getattr(signal, name))
    assert rc == code and "Traceback" not in err, err
    assert err.strip().splitlines()[-1].endswith(f"stopped by {name}; the last complete checkpoint is kept: "
                                                 f"continue with --resume {out}"), err
    assert checkpoint.check_run(out).raw["step"] > 0


def test_a_stop_while_the_writer_thread_starts_lands_after_it_and_its_write_completes(tmp_path):
    """SIGINT arriving while the checkpoint writer's thread starts (on a busy machine that window is wide enough to
    be hit: the signal test above failed so in 2 of 25 runs beside a CPU hog): the stop is raised once the thread
    runs and is tracked, and `join` waits for its write. Catches the stop left to land inside Thread.start (the
    thread is then never joinable: 'cannot join thread before it is started', a traceback instead of the one-line
    stop, and the folder unlocked under a write)."""
    import os
    import signal
    import threading
    import time

    from auvjax import entry

    def slow_save(directory, host, cfg, include_buffer=True, seed=None):
        time.sleep(0.2)
        (directory / "written").write_text(str(host))

    start = threading.Thread.start

    def start_under_a_signal(thread):
        os.kill(os.getpid(), signal.SIGINT)
        start(thread)

    saver = checkpoint.BackgroundSaver()
    previous = signal.signal(signal.SIGINT, entry._stop)
    try:
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(checkpoint, "save", slow_save)
            patch.setattr(checkpoint, "host_copy", lambda state, include_buffer: state)
            patch.setattr(entry, "_stops", [])
            patch.setattr(threading.Thread, "start", start_under_a_signal)
            with pytest.raises(entry.Stopped):
                saver.save(tmp_path, "state", None)
            assert entry._stops == [signal.SIGINT]
            saver.join()  # inside: the thread looks up the stubbed `save` whenever it gets to run
    finally:
        signal.signal(signal.SIGINT, previous)
    assert (tmp_path / "written").read_text() == "state"


def test_a_policy_loads_from_a_checkpoint_of_an_older_layout(uninterrupted, tmp_path):
    """A checkpoint whose environment state has another layout (here: a field removed, as in checkpoints written
    before it existed) cannot be resumed, but its policy loads (evaluate, load_policy check the agent alone, the same
    way). Catches load_policy checking the whole train state (committed runs of older code no longer load)."""
    d = _copy_run(uninterrupted, tmp_path / "run")
    raw = checkpoint.read_state_dict(d / checkpoint.CHECKPOINT)
    del raw["env"]["meas"]["nu"]
    _rewrite(d / checkpoint.CHECKPOINT, raw)
    with pytest.raises(files.FileFormatError, match="does not match"):
        checkpoint.check_run(d)
    policy = checkpoint.load_policy(d)
    np.testing.assert_array_equal(np.asarray(_first_leaf(policy.actor_params)),
                                  np.asarray(_first_leaf(raw["agent"]["actor_params"])))


def _first_leaf(tree):
    import jax

    return jax.tree.leaves(tree)[0]
