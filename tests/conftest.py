"""Shared fixtures: a tiny training configuration that compiles and runs in seconds."""
import os
import sys

import pytest


CACHE_OPTIONS = ("jax_enable_compilation_cache", "jax_compilation_cache_dir",
                 "jax_persistent_cache_min_compile_time_secs", "jax_persistent_cache_min_entry_size_bytes")


@pytest.fixture(autouse=True)
def _keep_jax_cache_config():
    """A CLI run in this process sets its compilation-cache options (bench_peers turns the cache off for its cold
    timings): put the session's back after each test, so the tests after it in the worker keep their caches."""
    import jax

    saved = {k: jax.config.values[k] for k in CACHE_OPTIONS}
    yield
    for k, v in saved.items():
        if jax.config.values[k] != v:
            jax.config.update(k, v)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """A private executable cache folder, nothing of it kept in memory afterwards (JAX's own cache is left as it
    is)."""
    from auvjax import programs

    folder = tmp_path / "executables"
    monkeypatch.setattr(programs, "cache_folder", lambda: folder)
    yield folder
    programs.forget()


@pytest.fixture(scope="session")
def tiny_cfg():
    """The `tiny` preset."""
    from auvjax.train import preset_config  # here, not at the top: the controller starts its workers without JAX

    return preset_config("tiny")


@pytest.fixture(scope="module")
def no_figures():
    """`train.run` without its three PNGs (about 1 s a run), for a module whose runs are read through their
    checkpoints, logs and eval.json; test_train's run checks the figures."""
    from auvjax import train

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(train, "write_figures", lambda *args, **kwargs: None)
        yield


def pytest_configure(config):
    """Share one persistent XLA compilation cache between the test process and the CLIs it starts."""
    import tempfile

    # Test shapes are tiny, so compile time dominates: trade XLA's backend optimisation for 3-5x faster compiles
    # (in this process and in every CLI or kernel it starts), and XLA:CPU's MLIR fusion emitters for its older
    # LLVM IR ones (about half the compile time of the tiny training program again: 8.8 s -> 4.9 s on a 2-core EPYC).
    # Results stay deterministic run to run.
    fast = ("--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true "
            "--xla_cpu_use_fusion_emitters=false")
    if fast not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + fast).strip()
    # no Python tracebacks in the programs' source locations: tracing and lowering the suite's hundreds of
    # programs is most of its time, and the locations only serve error messages and dumps (same results)
    os.environ.setdefault("JAX_TRACEBACK_IN_LOCATIONS_LIMIT", "0")
    cache = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "auvjax-xla-cache"))
    os.environ.setdefault("AUVJAX_COMPILE_CACHE", cache)  # the CLIs' cache (cli.use_compile_cache): never ~/.cache
    # every program cached, however quick its compile: the tests compile hundreds of small ones (the quick tier with
    # the cache warm, side by side on a 2-core EPYC: 111 s with a 0.5 s floor, 97 s with none)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    # JAX reads its flags from these variables when it is first imported: in a worker, after this hook (the
    # controller never imports it, and starts its workers 2 s sooner); a process that imported it already is told
    if "jax" in sys.modules:
        import jax

        jax.config.update("jax_traceback_in_locations_limit", int(os.environ["JAX_TRACEBACK_IN_LOCATIONS_LIMIT"]))
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs",
                          float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


# The modules that train and evaluate the `tiny` preset in this process run in one worker, one after another: they
# share its traced and compiled programs (the trainer, the evaluation rollouts), which a second worker would trace
# again. Every other module is a group of its own. pytest-xdist (3.9 here) hands the groups out largest first, by
# their number of tests, whatever their collection order (a longest-first order by module time, put back with
# --no-loadscope-reorder, showed no gain: docs/decisions.md).
TINY_RUNS = ("test_resume.py", "test_train.py", "test_nstep.py", "test_export.py", "test_fresh_seeds.py",
             "test_cli_errors.py", "test_tensorboard.py", "test_programs.py", "test_gym.py")


def _group(item) -> str:
    return "tiny-runs" if item.path.name in TINY_RUNS else item.path.name


def pytest_collection_modifyitems(config, items):
    """Leave the `benchmark` tests out unless the -m expression names them (so `-m "not slow"` does not bring them
    in), and put each test in its worker group."""
    if "benchmark" not in (config.option.markexpr or ""):
        benchmarks = [item for item in items if item.get_closest_marker("benchmark")]
        if benchmarks:
            config.hook.pytest_deselected(items=benchmarks)
            items[:] = [item for item in items if not item.get_closest_marker("benchmark")]
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """An xdist worker ends here, its results already with the controller: leave without the interpreter's teardown,
    where JAX frees the thousands of programs it compiled and pytest collects garbage over them, while the
    controller waits (on a 2-core EPYC the quick tier ended 4.2-4.8 s after its last test, now 1.2-1.3 s)."""
    if hasattr(config, "workerinput"):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(config.workeroutput.get("exitstatus", 0))
