"""The sweep command line's refusals: bad spec files and flags, unusable output folders, an earlier or a running
sweep in --out, misused --distributed flags and an unreachable coordinator each end in one line on stderr (no
traceback) with exit code 2, and a disk that fills up during the run in one line with exit code 1. Also the
default device split (one device per core)."""
import errno
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from auvjax import checkpoint, files, sweep
from auvjax.sharding import host_cores
from tests.test_sweep import _strict

ROOT = Path(__file__).resolve().parents[1]
PREFIX = "python -m auvjax.sweep: error:"
ONE_MEMBER = ["--preset", "tiny", "--no-progress", "--no-plot", "--devices", "1"]


def _fails(argv, capsys, code=2) -> str:
    """Run the CLI in this process; assert the exit code and a single error line; return that line."""
    with pytest.raises(SystemExit) as exc:
        sweep.main(argv)
    assert exc.value.code == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(PREFIX) and "Traceback" not in err[0], err
    return err[0]


def _cli(*argv, timeout=120) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "auvjax.sweep", *argv], capture_output=True, text=True, env=env,
                          timeout=timeout)


@pytest.mark.parametrize("content, words", [
    ('{"seed": "abc"}', ["seed", "between 0 and 2147483647"]),
    ('{"seed": 1.5}', ["seed", "integer"]),
    ('{"sample_seed": true}', ["sample_seed", "between 0 and 9223372036854775807"]),
    ('{"sample_seed": [1]}', ["sample_seed", "integer"]),
    ('{"preset": ["tiny"]}', ["preset", "expected one of paper, paper-state, ", "tiny"]),
    ('{"preset": 3}', ["preset", "expected one of"]),
    ('{"seeds": 100000000000}', ["seeds", "between 1 and 1000000"]),
    ('{"seeds": [1, "a"]}', ["seeds", "distinct seeds between 0 and 2147483647"]),
    ('{"num_samples": 1e12, "random": {"xi": "uniform:0:1"}}', ["num_samples", "between 1 and 1000000"]),
    ('{"members_per_program": "all"}', ["members_per_program", "integer"]),
    ('{"select": 1}', ["select", "mse, steady"]),
    ('{"seeds": NaN}', ["not valid strict JSON", "NaN"]),
    (b'\xff\xfe{"seeds": 2}', ["not UTF-8"]),
    ('[1, 2]', ["JSON object"]),
])
def test_bad_spec_files_are_one_line_naming_the_key_and_range(content, words, tmp_path, capsys):
    """Mistakes: a spec value used before its type is checked (range('abc'), int([1]), a list looked up in a
    dict: tracebacks), the seed range built before the count is bounded (a MemoryError), or the file decoded
    without catching UnicodeDecodeError."""
    path = tmp_path / "spec.json"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    err = _fails(["--spec", str(path), "--dry-run", "--devices", "1"], capsys)
    assert "--spec" in err
    for w in words:
        assert w in err, err


@pytest.mark.parametrize("argv, words", [
    (["--seeds", "100000000000"], ["--seeds", "between 1 and 1000000"]),
    (["--seeds", "10", "--seed", "2147483640"], ["--seeds", "2147483647"]),
    (["--seeds", "600000", "--grid", "actor_lr=1e-3,2e-3"], ["--seeds", "1200000 members", "at most 1000000"]),
    (["--seeds", "1,1"], ["--seeds", "distinct"]),
    (["--coordinator-address", "127.0.0.1:1234"], ["--coordinator-address", "needs --distributed"]),
    (["--distributed", "--devices", "2"], ["--devices", "not with --distributed"]),
    (["--distributed", "--num-processes", "2", "--process-id", "2"], ["--process-id", "between 0 and 1"]),
    (["--distributed", "--coordinator-address", "host"], ["--coordinator-address", "HOST:PORT"]),
])
def test_bad_flags_are_one_line(argv, words, capsys):
    """Mistakes: the seed count checked after tuple(range(...)) is built (a huge count allocates ~100 GB), the
    population size never bounded, or --distributed flags accepted that can never work."""
    err = _fails(["--preset", "tiny", "--dry-run", *argv], capsys)
    for w in words:
        assert w in err, err


def test_unusable_output_folders_are_refused_before_training(tmp_path, capsys):
    """Mistake: --out created (or found unusable) only when the outputs are written, after the training: a
    traceback then, and the work lost."""
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    assert "is a file" in _fails([*ONE_MEMBER, "--out", str(a_file)], capsys)
    assert "is a file" in _fails([*ONE_MEMBER, "--out", str(a_file / "under")], capsys)
    assert "empty string" in _fails([*ONE_MEMBER, "--out", ""], capsys)  # not the default folder, silently
    if os.geteuid() != 0:  # root writes into read-only folders
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        assert "not writable" in _fails([*ONE_MEMBER, "--out", str(ro / "sweep")], capsys)


def test_an_earlier_sweep_is_refused_without_overwrite(tmp_path, capsys):
    """Mistake: an existing sweep folder silently overwritten (or merged with, old best/ files staying)."""
    out = tmp_path / "sweep"
    (out / "best").mkdir(parents=True)
    (out / "members.json").write_text("[]")
    (out / "best" / "eval.json").write_text("{}")
    err = _fails([*ONE_MEMBER, "--out", str(out)], capsys)
    assert "already holds a sweep" in err and "--overwrite" in err
    assert (out / "members.json").read_text() == "[]"  # untouched


def test_a_locked_sweep_folder_is_refused_even_with_overwrite(tmp_path, capsys):
    """Mistake: the folder not locked (or the lock taken after the overwrite check), so two sweeps write into
    one folder at once."""
    out = files.ensure_dir(tmp_path / "sweep")
    with files.RunLock(out):
        err = _fails([*ONE_MEMBER, "--out", str(out), "--overwrite"], capsys)
    assert "in use by another process" in err


@pytest.mark.slow
def test_a_disk_that_fills_up_during_the_run_is_one_line_and_exit_1(tmp_path, capsys, monkeypatch):
    """Mistake: an OSError of the final writes escaping as a traceback (or exit 2, which says 'bad input')."""
    real = files.write_bytes

    def full(path, data):
        if Path(path).name == "members.json":
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, data)

    monkeypatch.setattr(files, "write_bytes", full)
    with pytest.raises(SystemExit) as exc:
        sweep.main([*ONE_MEMBER, "--out", str(tmp_path / "sweep")])
    assert exc.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(PREFIX) and "members.json" in err[-1] and "No space left" in err[-1], err
    assert not any("Traceback" in line for line in err)


@pytest.mark.slow
def test_distributed_without_or_with_an_unreachable_coordinator_is_one_line():
    """Mistakes: jax.distributed.initialize's ValueError escaping as a traceback, or an unreachable coordinator
    waited on until jax aborts the process from C++ (minutes, then a core dump)."""
    none = _cli("--preset", "tiny", "--dry-run", "--distributed", timeout=60)
    assert none.returncode == 2 and none.stderr.strip().startswith(PREFIX), none.stderr
    assert len(none.stderr.strip().splitlines()) == 1 and "--coordinator-address" in none.stderr
    # Process 1 of 2 looks for a coordinator on a port where nothing listens (process 0 would start it).
    lost = _cli("--preset", "tiny", "--dry-run", "--distributed", "--coordinator-address", "127.0.0.1:9",
                "--num-processes", "2", "--process-id", "1", "--coordinator-timeout", "2", timeout=60)
    assert lost.returncode == 2, lost.stderr
    line = lost.stderr.strip().splitlines()[-1]
    assert line.startswith(PREFIX) and "--coordinator-timeout" in line and "127.0.0.1:9" in line, lost.stderr
    assert "Traceback" not in lost.stderr and "Check failure" not in lost.stderr


@pytest.mark.slow
def test_default_splits_the_host_cpu_into_one_device_per_core():
    """Mistake: the sweep left on JAX's single CPU device (half of a 2-core machine idle)."""
    done = _cli("--preset", "tiny", "--dry-run", "--seeds", "3", timeout=60)
    assert done.returncode == 0, done.stderr
    assert f"on {host_cores()} device(s)" in done.stderr
    assert len(done.stdout.splitlines()) == 3  # the member list


@pytest.mark.slow
def test_overwrite_replaces_an_earlier_sweep_and_every_json_is_strict(tmp_path, capsys):
    """Mistakes: --overwrite leaving the earlier sweep's files (a stale reduction.png beside new numbers), or a
    swept tau_max=inf (the documented 'no saturation' default) written as Infinity into members.json,
    best/eval.json, settings.json or sweep.json."""
    out = tmp_path / "sweep"
    (out / "best").mkdir(parents=True)
    for name in ("members.json", "reduction.png", "best/eval.json"):
        (out / name).write_text("stale")
    assert sweep.main([*ONE_MEMBER, "--grid", "tau_max=2000/2000/200,inf", "--out", str(out), "--overwrite"]) == 0
    capsys.readouterr()
    assert not (out / "reduction.png").exists()  # --no-plot: the stale one is gone, not kept
    for path in [*out.rglob("*.json"), out / "curves.jsonl"]:
        for line in path.read_text().splitlines() if path.suffix == ".jsonl" else [path.read_text()]:
            _strict(line)
    rows = _strict((out / "members.json").read_text())
    assert [r["tau_max"] for r in rows] == [[2000.0, 2000.0, 200.0], ["inf", "inf", "inf"]]
    settings = _strict((out / "settings.json").read_text())
    assert {json.dumps(s["tau_max"]) for s in settings} == {json.dumps(r["tau_max"]) for r in rows}
    assert _strict((out / "sweep.json").read_text())["grid"]["tau_max"][1] == ["inf", "inf", "inf"]
    assert _strict((out / "best" / "eval.json").read_text())["stream"] == "test"
    policy = checkpoint.load_policy(out / "best")  # best/ stays a loadable run folder
    assert policy.config.env.sim.plant.tau_max in ((2000.0, 2000.0, 200.0), (math.inf,) * 3)


def test_spec_values_keep_their_precision(tmp_path):
    """Mistake: spec numbers turned into text with the short %g form before parsing (0.0012345678 -> 0.00123457),
    so the member trains with another value than the spec names."""
    path = tmp_path / "spec.json"
    path.write_text(json.dumps({"preset": "tiny", "grid": {"actor_lr": [0.0012345678], "q_weight": [[1.25, 2.5, 1]]},
                                "random": {"critic_lr": {"dist": "choice", "values": [0.00023456789]}}}))
    spec, members, _, _ = sweep.parse(["--spec", str(path)])
    m = members[0]
    assert m.cfg.td3.actor_lr == 0.0012345678 and m.cfg.td3.critic_lr == 0.00023456789
    assert m.cfg.env.q_weight == (1.25, 2.5, 1.0)
    assert spec.to_dict()["random"]["critic_lr"] == "choice:0.00023456789"


@pytest.mark.parametrize("text, words", [
    ('{"preset": "tiny", "preset": "paper"}', ["duplicate key 'preset'"]),
    ('{"preset": "tiny", "grid": {"gamma": [0.9], "gamma": [0.8]}}', ["duplicate key 'gamma'"]),
    ('{"preset": "tiny", "random": {"gamma": {"dist": "uniform", "low": 0.9, "high": 0.95, "hgih": 1}}}',
     ["random: gamma: unknown key 'hgih'"]),
    ("[" * 100_000 + "]" * 100_000, ["nests lists or objects too deeply"]),
    ('{"preset": "tiny", "grid": {"gamma": [[[[[[[[0.9]]]]]]]]}}', ["more than 8 deep"]),
    ('{"preset": "tiny"}' + " " * (1 << 20), ["larger than 1048576 bytes"]),
])
def test_a_spec_is_bounded_and_unambiguous(text, words, tmp_path, capsys):
    """Mistakes: a spec's duplicate keys resolved last-wins (at the top or inside a grid), an unknown key of a
    random entry ignored (a typo'd bound silently defaulted), a deep spec ending in RecursionError, and a spec read
    without bound (--spec /dev/zero until MemoryError)."""
    path = tmp_path / "spec.json"
    path.write_text(text)
    err = _fails(["--spec", str(path), "--dry-run", "--devices", "1"], capsys)
    assert "--spec" in err and all(w in err for w in words), err


def test_a_coordinator_that_does_not_resolve_fails_at_once(capsys):
    """Mistake: --coordinator-address nohost:1 accepted, then waited for until --coordinator-timeout (120 s)."""
    err = _fails(["--preset", "tiny", "--distributed", "--coordinator-address", "nohost.invalid:1",
                  "--num-processes", "2", "--process-id", "0", "--coordinator-timeout", "1"], capsys)
    assert "--coordinator-address" in err and "does not resolve" in err, err


def test_a_base_flag_every_member_ignores_is_refused(capsys):
    """Mistake: --families given to a sweep whose members all follow a fixed circle, taken silently; a member with
    a mix reference (swept here) does use it, so that sweep is accepted."""
    err = _fails(["--preset", "tiny", "--families", "circle+line", "--dry-run", "--devices", "1"], capsys)
    assert "--families" in err and "has no effect here" in err, err
    sweep.parse(["--preset", "tiny", "--families", "circle+line", "--static-grid", "reference=circle,mix"])
