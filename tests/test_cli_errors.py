"""Bad output locations, device counts and compilation caches: one stderr line naming the flag, exit 2, before any
work (issue 11), and the persistent compilation cache (issue 15): where it goes, that it is honoured, that it is
wired into the CLIs, and `bench train`'s cold and warm time to quality.

The CLIs run in-process (`main(argv)`) with their compute function replaced by one that fails the test if called,
so a check made after the work (the bug of issue 11) fails here; subprocesses only where a fresh JAX is needed.
"""
import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from auvjax import bench, cli, files, programs, rollout, sharding
from auvjax.bench import sim as bench_sim
from auvjax.bench import train as bench_train

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import heading_bifurcation  # noqa: E402
import paper_table1  # noqa: E402
import robustness  # noqa: E402

ROOT_USER = hasattr(os, "geteuid") and os.geteuid() == 0


def _no_work(*_, **__):
    raise AssertionError("the heavy work started before the output check")


# (name, main, argv before --out, --out kind, attribute replaced by _no_work)
CLIS = [
    ("rollout", rollout.main, ["--horizon", "1", "--num-rollouts", "2", "--devices", "1"], "dir",
     (rollout, "make_rollout")),
    ("bench sim", bench.main, ["sim", "--quick", "--devices", "1"], "file", (bench_sim, "check_agreement")),
    ("bench train", bench.main, ["train", "--quick"], "file", (bench_train, "quick_config")),
    ("bench ttq", bench.main, ["ttq", "--quick"], "file", (bench_train, "quick_config")),
    ("paper_table1", paper_table1.main, ["--tiny", "--devices", "1"], "dir", (paper_table1, "train_seeds")),
    ("robustness", robustness.main, ["--tiny", "--devices", "1"], "dir", (robustness, "load_or_train")),
    ("heading_bifurcation", heading_bifurcation.main, ["--tiny", "--devices", "1"], "dir",
     (heading_bifurcation, "make_rollout")),
]


def _bad_outs(tmp_path: Path, kind: str) -> dict:
    """The bad --out values of one CLI: the wrong kind of existing entry, a path under a file, the empty string."""
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    a_dir = tmp_path / "a_dir"
    a_dir.mkdir()
    wrong = a_file if kind == "dir" else a_dir  # a file where a folder is wanted, and the other way round
    return {"wrong kind": str(wrong), "under a file": str(a_file / "sub" / "out"), "empty": ""}


def _one_error_line(capsys, flag: str) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and flag in lines[0] and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("name,main,argv,kind,compute", CLIS, ids=[c[0] for c in CLIS])
def test_bad_out_one_line_exit_2_before_work(name, main, argv, kind, compute, tmp_path, monkeypatch, capsys):
    """Every --out that cannot be written (a file for a folder or a folder for a file, a path under a file, the
    empty string) is one line naming --out and exit 2, before the compute (catches: the check made after the work,
    `--out ""` silently taken as the current folder or the default, a traceback instead of the line)."""
    monkeypatch.setattr(*compute, _no_work)
    monkeypatch.chdir(tmp_path)
    for case, out in _bad_outs(tmp_path, kind).items():
        before = sorted(p.name for p in tmp_path.iterdir())
        with pytest.raises(SystemExit) as exc:
            main([*argv, "--out", out])
        assert exc.value.code == 2, (name, case)
        line = _one_error_line(capsys, "--out")
        assert "error: argument --out" in line, (name, case, line)
        assert sorted(p.name for p in tmp_path.iterdir()) == before, (name, case)  # nothing created
        assert not (tmp_path / "a_file").is_dir()


@pytest.mark.skipif(ROOT_USER, reason="root ignores folder permissions")
@pytest.mark.parametrize("name,main,argv,kind,compute", CLIS, ids=[c[0] for c in CLIS])
def test_read_only_out_one_line_exit_2(name, main, argv, kind, compute, tmp_path, monkeypatch, capsys):
    """A --out in (or under) a read-only folder is one line naming --out and exit 2 before the compute (catches a
    check that only looks at the path's type, not whether it can be written)."""
    monkeypatch.setattr(*compute, _no_work)
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        for out in (locked / "out.json" if kind == "file" else locked, locked / "sub" / "out"):
            with pytest.raises(SystemExit) as exc:
                main([*argv, "--out", str(out)])
            assert exc.value.code == 2, (name, out)
            _one_error_line(capsys, "--out")
            assert list(locked.iterdir()) == []
    finally:
        locked.chmod(0o700)


def test_bench_train_bad_ttq_out(tmp_path, monkeypatch, capsys):
    """`bench train --ttq-out` is checked before the work as well, and the line names --ttq-out, not --out (catches
    a check of --out alone, or an empty --ttq-out taken as 'not given')."""
    monkeypatch.setattr(bench_train, "quick_config", _no_work)
    (tmp_path / "a_dir").mkdir()
    for bad in (str(tmp_path / "a_dir"), ""):
        with pytest.raises(SystemExit) as exc:
            bench.main(["train", "--quick", "--out", str(tmp_path / "ok.json"), "--ttq-out", bad])
        assert exc.value.code == 2
        assert "argument --ttq-out" in _one_error_line(capsys, "--ttq-out")


def test_output_checks_accept_the_current_folder(tmp_path, monkeypatch):
    """`--out .` and a bare file name in the current folder are fine (catches a check that refuses the current
    folder as if it were an empty path, `files.ensure_dir(Path("."))`)."""
    monkeypatch.chdir(tmp_path)
    assert cli.output_dir("p", "--out", ".") == Path(".")
    assert cli.output_file("p", "--out", "report.json") == Path("report.json")
    assert cli.output_dir("p", "--out", "new/folder").is_dir()


@pytest.mark.parametrize("code,exit_code", [(errno.ENOSPC, 1), (errno.EACCES, 2)])
def test_write_failure_at_the_end_is_one_line(code, exit_code, tmp_path, monkeypatch, capsys):
    """A write that fails after the work (a disk that filled up: exit 1; anything else: exit 2) is one line naming
    --out and the file, never a traceback (catches a write outside `cli.writing`, or one exit code for both)."""
    write = files.write_bytes

    def full(path, data):
        if programs.cache_folder() in Path(path).parents:  # an executable cache entry lands (no note on stderr)
            return write(path, data)
        raise OSError(code, os.strerror(code), str(path))

    monkeypatch.setattr(files, "write_bytes", full)
    with pytest.raises(SystemExit) as exc:
        rollout.main(["--horizon", "1", "--num-rollouts", "2", "--devices", "1", "--out", str(tmp_path / "r")])
    assert exc.value.code == exit_code
    line = _one_error_line(capsys, "--out")
    assert "metrics.json" in line and os.strerror(code) in line, line


def test_writing_maps_errors(capsys):
    """`cli.writing` passes a clean block through, maps OSErrors only, and names the output folder when the error
    names no file, as matplotlib's do (catches swallowing every exception, a line without a location)."""
    with cli.writing("p", "--out"):
        pass
    with pytest.raises(ValueError), cli.writing("p", "--out"):
        raise ValueError("not an I/O error")
    with pytest.raises(SystemExit) as exc, cli.writing("p", "--out", Path("runs/x")):
        raise OSError(errno.EDQUOT, "Disk quota exceeded")
    assert exc.value.code == 1
    assert _one_error_line(capsys, "--out") == "p: error: argument --out: cannot write runs/x: Disk quota exceeded"


# --- devices ------------------------------------------------------------------------------------------------------

def test_rollout_and_bench_sim_refuse_the_same_devices(tmp_path, monkeypatch, capsys):
    """`rollout` and `bench sim` refuse a --devices that does not divide the rollout count with the same line: the
    flag, the count and the allowed values (catches bench skipping the rows instead, or different rules)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(rollout, "make_rollout", _no_work)
    monkeypatch.setattr(bench_sim, "check_agreement", _no_work)
    lines = []
    for main, argv in ((rollout.main, ["--num-rollouts", "16", "--devices", "3", "--out", "unused"]),
                       (bench.main, ["sim", "--jax-n", "1,16", "--devices", "3", "--out", "unused.json"])):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        lines.append(_one_error_line(capsys, "--devices"))
    for line in lines:
        assert "argument --devices: must divide" in line and "(16); allowed: 1, 2, 4, 8, 16; got 3" in line, line
    assert "--num-rollouts (16)" in lines[0] and "--jax-n" in lines[1]
    assert not Path("unused").exists() and not Path("unused.json").exists()


def test_experiments_refuse_devices_that_do_not_divide(tmp_path, monkeypatch, capsys):
    """The experiment scripts apply the same rule to their rollout counts (catches an unchecked --devices that
    would fail inside make_rollout after training)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(paper_table1, "train_seeds", _no_work)
    monkeypatch.setattr(robustness, "load_or_train", _no_work)
    monkeypatch.setattr(heading_bifurcation, "make_rollout", _no_work)
    for main, argv, flag in ((paper_table1.main, ["--tiny", "--eval-rollouts", "4", "--tune-rollouts", "6"],
                              "--tune-rollouts (6)"),
                             (robustness.main, ["--tiny", "--eval-rollouts", "6"], "--eval-rollouts (6)"),
                             (heading_bifurcation.main, ["--tiny", "--rollouts", "6"], "--rollouts (6)")):
        with pytest.raises(SystemExit) as exc:
            main([*argv, "--devices", "4", "--out", "unused"])
        assert exc.value.code == 2
        assert flag in _one_error_line(capsys, "--devices")


@pytest.mark.slow
def test_default_devices_are_the_largest_divisor_of_the_count(tmp_path):
    """By default the host's cores, reduced to the largest count that divides the rollouts; an explicit count that
    does not divide is refused (catches the old default of one device, min() or gcd() for the largest divisor,
    and a default that is refused like an explicit value). A fresh process with 6 pretend cores."""
    code = ("import json, sys\n"
            "from auvjax import cli, sharding\n"
            "sharding.host_cores = lambda: 6\n"
            "out = [cli.split_devices('p', None, {'--n': n}) for n in (12, 8, 7, 1)]\n"
            "out.append(cli.split_devices('p', None, {'--a': 8, '--b': 12}))\n"
            "out.append(cli.split_devices('p', None, {'--n': 7}, adapt=False))\n"
            "import jax\n"
            "out.append(len(jax.devices()))\n"
            "print(json.dumps(out))\n"
            "cli.split_devices('p', 4, {'--n': 6})\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == [6, 4, 1, 1, 4, 6, 6]
    assert proc.returncode == 2 and proc.stderr.strip().splitlines()[-1] == \
        "p: error: argument --devices: must divide --n (6); allowed: 1, 2, 3, 6; got 4", proc.stderr


def test_largest_divisor():
    """sharding.largest_divisor (catches an off-by-one at the cap and 0 for n below the cap)."""
    assert [sharding.largest_divisor(n, 4) for n in (1, 2, 3, 4, 6, 7, 8, 9, 12)] == [1, 2, 3, 4, 3, 1, 4, 3, 4]


# --- the compilation cache ----------------------------------------------------------------------------------------

def test_compile_cache_dir_precedence(monkeypatch, tmp_path):
    """The flag, then AUVJAX_COMPILE_CACHE, then JAX_COMPILATION_CACHE_DIR, then $XDG_CACHE_HOME/auvjax/jax, then
    ~/.cache/auvjax/jax; '0', 'off' and '' (any case, spaces) turn it off (catches a swapped precedence, an
    'off' taken as a folder name, a relative XDG_CACHE_HOME used although the spec says to ignore it)."""
    for var in (cli.COMPILE_CACHE_ENV, "JAX_COMPILATION_CACHE_DIR", "XDG_CACHE_HOME"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cli.compile_cache_dir() == (tmp_path / "home" / ".cache" / "auvjax" / "jax", "default")
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/cache")
    assert cli.compile_cache_dir()[0] == tmp_path / "home" / ".cache" / "auvjax" / "jax"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cli.compile_cache_dir()[0] == tmp_path / "xdg" / "auvjax" / "jax"
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jaxdir"))
    assert cli.compile_cache_dir()[0] == tmp_path / "jaxdir"
    monkeypatch.setenv(cli.COMPILE_CACHE_ENV, str(tmp_path / "mine"))
    assert cli.compile_cache_dir() == (tmp_path / "mine", f"environment variable {cli.COMPILE_CACHE_ENV}")
    assert cli.compile_cache_dir(str(tmp_path / "flag")) == (tmp_path / "flag", "argument --compile-cache")
    for off in ("0", "off", "OFF", "", " "):
        monkeypatch.setenv(cli.COMPILE_CACHE_ENV, off)
        assert cli.compile_cache_dir()[0] is None, off
        assert cli.compile_cache_dir(off)[0] is None, off
    assert cli.compile_cache_dir(str(tmp_path / "flag"))[0] == tmp_path / "flag"  # the flag beats an 'off' variable


def test_the_test_session_never_uses_the_home_cache():
    """conftest.py points AUVJAX_COMPILE_CACHE at a temporary folder, so no CLI or notebook the tests start writes
    into ~/.cache (catches the conftest line going missing)."""
    folder, source = cli.compile_cache_dir()
    assert source == f"environment variable {cli.COMPILE_CACHE_ENV}"
    assert folder is None or not str(folder).startswith(str(cli.user_cache_dir().parent.parent))


def test_use_compile_cache_sets_jax_options(tmp_path, monkeypatch, capsys):
    """On: the folder, every program cached (min compile time and entry size 0); off: disabled. An unwritable
    explicit folder is a one-line error naming its source; an unwritable default only turns the cache off, with a
    note (catches the min compile time left at JAX's 1 s, which skips the tiny preset's training chunk)."""
    assert cli.use_compile_cache(str(tmp_path / "c")) == tmp_path / "c" and (tmp_path / "c").is_dir()
    assert jax.config.values["jax_compilation_cache_dir"] == str(tmp_path / "c")
    assert jax.config.values["jax_persistent_cache_min_compile_time_secs"] == 0
    assert jax.config.values["jax_persistent_cache_min_entry_size_bytes"] == 0
    assert jax.config.values["jax_enable_compilation_cache"] is True
    assert cli.use_compile_cache("off") is None
    assert jax.config.values["jax_compilation_cache_dir"] is None
    assert jax.config.values["jax_enable_compilation_cache"] is False
    a_file = tmp_path / "f"
    a_file.write_text("x")
    with pytest.raises(cli.UsageError, match="argument --compile-cache"):
        cli.use_compile_cache(str(a_file))
    monkeypatch.setenv(cli.COMPILE_CACHE_ENV, str(a_file / "sub"))
    with pytest.raises(SystemExit) as exc:
        cli.use_compile_cache(None, prog="p")
    assert exc.value.code == 2 and cli.COMPILE_CACHE_ENV in _one_error_line(capsys, cli.COMPILE_CACHE_ENV)
    for var in (cli.COMPILE_CACHE_ENV, "JAX_COMPILATION_CACHE_DIR"):
        monkeypatch.delenv(var)
    monkeypatch.setenv("XDG_CACHE_HOME", str(a_file))
    assert cli.use_compile_cache(None, prog="p") is None
    assert "note: compilation cache off" in capsys.readouterr().err


@pytest.mark.parametrize("main,argv,compute", [
    (rollout.main, ["--devices", "1", "--out", "o"], (rollout, "make_rollout")),
    (bench.main, ["sim", "--quick", "--devices", "1", "--out", "o.json"], (bench_sim, "check_agreement")),
    (bench.main, ["train", "--quick", "--out", "o.json"], (bench_train, "quick_config")),
    (heading_bifurcation.main, ["--tiny", "--devices", "1", "--out", "o"], (heading_bifurcation, "make_rollout")),
], ids=["rollout", "bench sim", "bench train", "heading_bifurcation"])
def test_clis_take_the_compile_cache_flag(main, argv, compute, tmp_path, monkeypatch, capsys):
    """The CLIs have --compile-cache and apply it before the work: a folder that cannot be written is refused in
    one line naming the flag (catches a CLI that lacks the flag or never calls cli.use_compile_cache)."""
    monkeypatch.setattr(*compute, _no_work)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--compile-cache", str(tmp_path / "a_file")])
    assert exc.value.code == 2
    assert "argument --compile-cache" in _one_error_line(capsys, "--compile-cache")


def _compile_in_fresh_process(env_updates: dict, args: list[str], cwd: Path) -> subprocess.Popen:
    code = ("import sys\n"
            "from auvjax import cli\n"
            "cli.use_compile_cache(sys.argv[1] if len(sys.argv) > 1 else None)\n"
            "import jax, jax.numpy as jnp\n"
            "jax.jit(lambda x: jnp.tanh(x) * 3.0 + x.sum())(jnp.arange(5.0)).block_until_ready()\n")
    env = {**os.environ, **env_updates}
    return subprocess.Popen([sys.executable, "-c", code, *args], env=env, cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_compile_cache_is_honoured(tmp_path):
    """A tiny jitted function compiled in a fresh process writes cache entries into the folder the flag or
    AUVJAX_COMPILE_CACHE names, and none anywhere with 'off', not even in JAX's own JAX_COMPILATION_CACHE_DIR
    (catches a folder set after the first compile, a min compile time that skips small programs, an 'off' that
    leaves JAX's variable in charge)."""
    jax_dir = tmp_path / "jax-env-dir"
    jax_dir.mkdir()
    cases = {"flag": ({}, [str(tmp_path / "flag")]),
             "env": ({cli.COMPILE_CACHE_ENV: str(tmp_path / "env")}, []),
             "flag off": ({cli.COMPILE_CACHE_ENV: str(tmp_path / "unused")}, ["off"]),
             "env off": ({cli.COMPILE_CACHE_ENV: "0"}, [])}
    procs = {name: _compile_in_fresh_process({"JAX_COMPILATION_CACHE_DIR": str(jax_dir), **env}, args, tmp_path)
             for name, (env, args) in cases.items()}
    for name, proc in procs.items():
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, (name, err)
    entries = lambda d: [p for p in d.rglob("*") if p.is_file()] if d.exists() else []
    assert entries(tmp_path / "flag") and entries(tmp_path / "env")
    assert not entries(tmp_path / "unused") and not entries(jax_dir)


# --- bench train: cold and warm time to quality ---------------------------------------------------------------------

def test_cold_warm_time_to_quality_runs_two_fresh_processes_on_one_cache():
    """`bench train` runs `bench ttq` twice in fresh processes on ONE temporary cache, empty for the first, and
    writes each seed's cold_s and warm_s into its per_seed row (catches two different folders, a cache already
    filled for the cold run, warm and cold swapped, a seed's times paired with another seed's, None times for a
    seed that never reached)."""
    calls = []

    def fake_run(cmd, **_):
        cache = Path(cmd[cmd.index("--compile-cache") + 1])
        out = Path(cmd[cmd.index("--out") + 1])
        mode = "cold" if not calls else "warm"
        calls.append((cmd, cache, sorted(p.name for p in cache.iterdir())))
        (cache / f"entry-{mode}").write_text("x")
        base = {"cold": 10.0, "warm": 2.0}[mode]
        rows = [{"seed": s, "reached_s": None if s == 102 else base + s - 100, "chunk": 3,
                 "train_s": 3 * base if s == 102 else base + s - 100} for s in (100, 101, 102)]
        files.write_json(out, {"per_seed": rows, "compile_s": base, "compiled_programs": [mode],
                               "environment": {}, "command": "x"})
        return subprocess.CompletedProcess(cmd, 0)

    block = bench.cold_warm_time_to_quality(["--seeds", "100,101,102", "--quick"], "prog", run=fake_run)
    (cold_cmd, cold_cache, cold_seen), (warm_cmd, warm_cache, warm_seen) = calls
    assert cold_cache == warm_cache and cold_seen == [] and warm_seen == ["entry-cold"]
    assert cold_cmd[1:5] == ["-m", "auvjax.bench", "ttq", "--seeds"] and "--quick" in warm_cmd
    assert not cold_cache.exists()  # the temporary cache is removed afterwards
    rows = {r["seed"]: r for r in block["per_seed"]}
    assert (rows[100]["cold_s"], rows[100]["warm_s"]) == (10.0, 2.0)
    assert (rows[101]["cold_s"], rows[101]["warm_s"]) == (11.0, 3.0)
    assert rows[101]["reached_s"] == rows[101]["cold_s"]
    # never reached: reached_s stays None, cold_s and warm_s are the training time after the last chunk
    assert rows[102]["reached_s"] is None and (rows[102]["cold_s"], rows[102]["warm_s"]) == (30.0, 6.0)
    assert block["compile_s"] == 10.0 and block["warm_compile_s"] == 2.0 and "environment" not in block
    assert block["compiled_programs"] == ["cold"] and block["warm_compiled_programs"] == ["warm"]
    axes = {"x": 0.5, "y": 0.5, "psi": 0.5}
    line = bench.format_seed({**rows[100], "vector_steps": 1, "test_reduction": axes, "test_reduction_median": axes,
                              "test_outcomes": {c: {"diverged": 0, "heading_lost": 0} for c in ("L", "LRL")}}, 8)
    assert "(cold 10.0 s, warm 2.0 s)" in line, line


def test_cold_warm_failure_is_one_line(capsys):
    """A failing ttq process ends bench train with one line and exit 1 (catches a traceback from reading the
    report the failed process never wrote)."""
    with pytest.raises(SystemExit) as exc:
        bench.cold_warm_time_to_quality([], "prog", run=lambda cmd, **_: subprocess.CompletedProcess(cmd, 3))
    assert exc.value.code == 1
    assert "cold time-to-quality run" in _one_error_line(capsys, "exited with 3")


@pytest.mark.parametrize("module", ["auvjax.train", "auvjax.sweep.cli", "auvjax.rollout", "auvjax.evaluate"])
def test_every_help_text_prints(module, capsys):
    """`--help` formats every flag's help with argparse's %-expansion: fails if a field's help text carries a bare
    '%' (a '13% of' reads as the format '%o' and --help ends in a TypeError traceback)."""
    import importlib
    with pytest.raises(SystemExit) as exit_info:
        importlib.import_module(module).main(["--help"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.startswith("usage:")


LONG = "a" * 300


def _long_path_cases(tmp_path):
    from auvjax import evaluate, train
    from auvjax.sweep import cli as sweep_cli

    run = tmp_path / "run"  # not a run: the path is refused before it is looked at
    return {"train --out": (lambda: train.parse(["--preset", "tiny", "--out", str(tmp_path / LONG)]), "--out"),
            "train --resume": (lambda: train.parse(["--resume", str(tmp_path / LONG)]), "--resume"),
            "rollout --out": (lambda: rollout.main(["--num-rollouts", "2", "--devices", "1", "--out",
                                                    str(tmp_path / LONG / "x")]), "--out"),
            "sweep --out": (lambda: sweep_cli.main(["--preset", "tiny", "--devices", "1", "--out",
                                                    str(tmp_path / LONG)]), "--out"),
            "evaluate RUN": (lambda: evaluate.main([str(tmp_path / LONG)]), "RUN"),
            "evaluate --json": (lambda: evaluate.main([str(run), "--json", str(tmp_path / (LONG + ".json"))]),
                                "--json")}


@pytest.mark.parametrize("case", ["train --out", "train --resume", "rollout --out", "sweep --out", "evaluate RUN",
                                  "evaluate --json"])
def test_an_over_long_path_is_one_line(case, tmp_path, capsys, monkeypatch):
    """A path component over 255 bytes: one line naming the flag and the limit, exit 2 (was OSError: File name too
    long). Mistake: a length check in one CLI's path but not another's (the check lives in files.check_length,
    which every output check calls)."""
    monkeypatch.setattr(rollout, "make_rollout", _no_work)
    call, flag = _long_path_cases(tmp_path)[case]
    with pytest.raises(SystemExit) as stop:
        call()
    assert stop.value.code == 2
    line = _one_error_line(capsys, flag)
    assert "bytes long (at most 255)" in line, line


def test_evaluate_refuses_an_empty_json_path(tmp_path, capsys):
    """Mistake: `--json ''` taken as 'no --json' (exit 0, nothing written)."""
    from auvjax import evaluate

    with pytest.raises(SystemExit) as stop:
        evaluate.main([str(tmp_path), "--json", ""])
    assert stop.value.code == 2 and "expected a path" in _one_error_line(capsys, "--json")


@pytest.mark.parametrize("env, words", [({"JAX_ENABLE_X64": "maybe"}, ["JAX_ENABLE_X64", "'maybe'"]),
                                        ({"JAX_PLATFORMS": "bogus"}, ["JAX_PLATFORMS", "'bogus'"]),
                                        ({"JAX_PLATFORMS": "cpu,bogus"}, ["JAX_PLATFORMS"])])
def test_bad_jax_environment_variables_are_one_line(env, words):
    """Mistake: the variables left to JAX, whose import (or first device) raises a traceback. `entry` checks them
    before JAX is imported; values JAX takes pass."""
    from auvjax import entry

    line = entry.environment_error(env)
    assert all(w in line for w in words), line
    for good in ({"JAX_ENABLE_X64": "True"}, {"JAX_ENABLE_X64": "0"}, {"JAX_PLATFORMS": "cpu"},
                 {"JAX_PLATFORMS": "cuda,cpu"}, {"JAX_PLATFORMS": ""}):
        assert entry.environment_error(good) is None, good


def test_a_cli_checks_the_environment_before_importing_jax():
    """The one subprocess check: `python -m auvjax.train` with JAX_ENABLE_X64=maybe exits 2 with one line naming the
    variable, before JAX is imported (so no traceback from JAX's import)."""
    env = {**os.environ, "JAX_ENABLE_X64": "maybe", "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-m", "auvjax.train", "--preset", "tiny"], env=env, cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "JAX_ENABLE_X64" in done.stderr, done.stderr


@pytest.mark.parametrize("argv, flag", [(["sim", "--jax-n", "1000000000"], "--jax-n"),
                                        (["sim", "--steps", "1000000000000"], "--steps"),
                                        (["sim", "--numpy-steps", "1000000000000"], "--numpy-steps")])
def test_bench_sim_sizes_are_bounded(argv, flag, capsys):
    """Mistake: unbounded sizes (--jax-n 10^9 allocated 12 GB and died; --steps 10^12 overflowed)."""
    with pytest.raises(SystemExit) as stop:
        bench.main(argv)
    line = _one_error_line(capsys, flag)
    assert stop.value.code == 2 and ("from 1 to 4194304" in line or "between 1 and 10000000" in line), line


def test_rollouts_that_will_not_fit_are_refused_before_allocating(tmp_path, monkeypatch, capsys):
    """On a host with 1 MB free, 4096 rollouts (~6.6 MB) are refused in one line naming --num-rollouts and what
    fits, before anything is allocated; 256 (~0.4 MB) fit. Mistake: no estimate at all (rollout and evaluate ran
    at 2 GB and more), or an estimate not compared with what is available."""
    monkeypatch.setattr(sharding, "host_memory_bytes", lambda: 10**6)
    monkeypatch.setattr(rollout, "make_rollout", _no_work)
    with pytest.raises(SystemExit) as stop:
        rollout.main(["--num-rollouts", "4096", "--devices", "1", "--out", str(tmp_path)])
    line = _one_error_line(capsys, "--num-rollouts")
    assert stop.value.code == 2 and "4096 rollouts need" in line and "or fewer" in line, line
    rollout.check_memory(rollout.cl.SimConfig(), 256, "--num-rollouts")


@pytest.mark.parametrize("argv, flag", [(["--families", "circle+line"], "--families"),
                                        (["--size-range", "5,10"], "--size-range"),
                                        (["--sensor-noise", "false", "--eta-white", "0.1"], "--eta-white"),
                                        (["--current-speed", "0.3"], "--current-speed")])
def test_a_flag_the_config_ignores_is_refused(argv, flag, capsys):
    """Mistake: flags with no effect taken silently (--families without a mix reference, --size-range without a
    drawn path, noise sizes without sensor noise, a current's settings without a current)."""
    from auvjax import train

    with pytest.raises(SystemExit) as stop:
        train.parse(["--preset", "tiny", *argv])
    assert stop.value.code == 2 and "has no effect here" in _one_error_line(capsys, flag)
    train.parse(["--preset", "realistic", "--eta-white", "0.1", "--current-speed", "0.3", "--out", "unused"])
