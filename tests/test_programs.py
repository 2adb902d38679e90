"""The executable cache (auvjax/programs.py): a hit loads the program whole, traces nothing and computes what the
compiled program computes; the key tells apart what changes a program and only that; a bad entry is a miss."""
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import programs, threefry
from auvjax.trainer import Trainer, compile_trainer, make_trainer


def _counting(trainer: Trainer, counts: dict) -> Trainer:
    """The trainer with init and chunk counting the times they are traced (a jitted function runs its Python once
    per trace)."""
    def counted(name, fn):
        def wrapped(*args):
            counts[name] += 1
            return fn(*args)
        return wrapped

    return trainer._replace(init=counted("init", trainer.init), chunk=counted("chunk", trainer.chunk))


def test_trainer_hit_traces_nothing_and_matches(cache, tiny_cfg):
    """The second compile_trainer of one config (in a new process: nothing kept in memory) loads both programs from
    disk and traces neither, and the loaded chunk gives the compiled one's state and metrics bit for bit (catches a
    hit path that traces init for the state shape, a chunk keyed on shapes that differ between the two paths so it
    always misses, and entries swapped between init and chunk)."""
    key = jax.random.key(3)
    counts = {"init": 0, "chunk": 0}
    init, chunk, compiled = compile_trainer(_counting(make_trainer(tiny_cfg), counts), key, tiny_cfg)
    assert sorted(compiled) == ["trainer-chunk", "trainer-init"] and counts["init"] >= 1 and counts["chunk"] == 1
    assert len(list(cache.glob("trainer-*.pkl"))) == 2
    first = chunk(init(key, tiny_cfg), tiny_cfg)

    programs.forget()
    counts = {"init": 0, "chunk": 0}
    init2, chunk2, compiled2 = compile_trainer(_counting(make_trainer(tiny_cfg), counts), key, tiny_cfg)
    assert compiled2 == [] and counts == {"init": 0, "chunk": 0}
    second = chunk2(init2(key, tiny_cfg), tiny_cfg)
    assert jax.tree.structure(first) == jax.tree.structure(second)
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(second)):
        np.testing.assert_array_equal(_raw(a), _raw(b))


def _raw(x) -> np.ndarray:
    """An array's values (a PRNG key's data)."""
    return np.asarray(threefry.keys_as_data(x))


def test_key_follows_what_shapes_the_program(tiny_cfg, monkeypatch):
    """A static field, the donated arguments, the package's source and XLA_FLAGS change the key; a traced value
    does not (catches a key without the config's static fields, which would load another config's program, and a
    key on traced values, which would compile every sweep member again)."""
    trainer = make_trainer(tiny_cfg)
    key = jax.random.key(0)
    base = programs.program_key("p", programs.Program(trainer.init, (key, tiny_cfg)))
    same = tiny_cfg.replace(td3=tiny_cfg.td3.replace(actor_lr=tiny_cfg.td3.actor_lr * 2))
    assert programs.program_key("p", programs.Program(trainer.init, (key, same))) == base
    assert programs.program_key("q", programs.Program(trainer.init, (key, tiny_cfg))) != base
    other = tiny_cfg.replace(num_envs=tiny_cfg.num_envs * 2)
    assert programs.program_key("p", programs.Program(trainer.init, (key, other))) != base
    assert programs.program_key("p", programs.Program(trainer.init, (key, tiny_cfg), (0,))) != base
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=true")
    assert programs.program_key("p", programs.Program(trainer.init, (key, tiny_cfg))) != base
    monkeypatch.undo()
    monkeypatch.setattr(programs, "source_digest", lambda *where: "edited")
    assert programs.program_key("p", programs.Program(trainer.init, (key, tiny_cfg))) != base


def test_the_source_digest_covers_the_files_a_module_reaches_and_no_other(tmp_path, monkeypatch):
    """A program's source digest covers its module, the package modules it imports at any depth (from inside a
    function too) and the package's __init__, and nothing else: an edit to a module it cannot reach keeps its
    executables (the edit loop's), an edit to one it can misses them. Catches a closure that stops at the first
    level or skips a function's import (a stale executable after an edit), and one that follows __init__'s lazy
    imports into the whole package (every edit a miss again)."""
    pkg = tmp_path / "auvjax"
    (pkg / "sub").mkdir(parents=True)
    text = {"__init__.py": "def late():\n    from auvjax import other\n", "a.py": "from auvjax import b\n\n\n"
            "def f():\n    from auvjax.sub import c\n", "b.py": "import auvjax.d\n", "d.py": "D = 1\n",
            "sub/__init__.py": "", "sub/c.py": "C = 1\n", "other.py": "O = 1\n"}
    for name, body in text.items():
        (pkg / name).write_text(body)
    digest = lambda module="auvjax.a": programs.source_digest.__wrapped__(module, str(pkg))
    base, whole = digest(), digest("test_module")
    (pkg / "other.py").write_text("O = 2\n")
    assert digest() == base and digest("test_module") != whole  # a test's function: the whole package
    outside = tmp_path / "test_outside.py"  # and a test's own module (catches a test's edited function served)
    outside.write_text("def f(x):\n    return x\n")
    monkeypatch.setitem(sys.modules, "test_outside", types.SimpleNamespace(__file__=str(outside)))
    first = digest("test_outside")
    outside.write_text("def f(x):\n    return x  # a comment\n")
    assert digest("test_outside") == first
    outside.write_text("def f(x):\n    return -x\n")
    assert digest("test_outside") != first
    for name in ("a.py", "b.py", "d.py", "sub/c.py", "__init__.py"):
        (pkg / name).write_text(text[name] + "E = 0\n")
        assert digest() != base, name
        (pkg / name).write_text(text[name])
    assert digest() == base


def test_the_source_digest_is_the_code_not_its_comments_or_docstrings(tmp_path):
    """A comment, a docstring or a blank line keeps a module's digest (the edit loop's most common edit keeps every
    executable); a function's first statement, a string that is not a docstring and a changed name do not
    (catches a digest of the file's bytes, one that drops a body's first statement whatever it is, and one that
    drops every string)."""
    pkg = tmp_path / "auvjax"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    body = '"""Module."""\nS = "s"\n\n\ndef f(x):\n    """Doc."""\n    return x + 1\n\n\ndef g(x):\n    return 2 * x\n'
    digest = lambda: programs.source_digest.__wrapped__("auvjax.m", str(pkg))
    (pkg / "m.py").write_text(body)
    base = digest()
    for same in (body.replace('"""Doc."""', '"""Another doc."""'), body.replace('"""Module."""', '"""Other."""'),
                 body.replace("return x + 1", "return x + 1  # one more"), "# a header\n" + body + "\n\n"):
        (pkg / "m.py").write_text(same)
        assert digest() == base, same
    for other in (body.replace("2 * x", "3 * x"), body.replace('S = "s"', 'S = "t"'), body.replace("def g", "def h")):
        (pkg / "m.py").write_text(other)
        assert digest() != base, other


def _double(x):
    return 2.0 * x


def test_bad_entry_is_compiled_again(cache, capsys):
    """A truncated entry is a miss with a note on stderr; it is compiled again and replaced, and then loads
    (catches a bad entry that raises from deep inside pickle, and one that is never replaced)."""
    program = programs.Program(_double, (jnp.arange(3.0),))
    got, compiled = programs.compile_programs({"double": program})
    path = programs.entry_path("double", program)
    assert compiled == ["double"] and path.exists()
    path.write_bytes(path.read_bytes()[:100])
    programs.forget()  # a new process
    got, compiled = programs.compile_programs({"double": program})
    assert compiled == ["double"] and "did not load" in capsys.readouterr().err
    loaded = programs.load("double", program)
    assert loaded is not None
    np.testing.assert_array_equal(np.asarray(loaded(jnp.arange(3.0))), [0.0, 2.0, 4.0])


def test_off_with_the_compilation_cache(tmp_path):
    """With JAX's compilation cache off there is no executable cache, and with it on the folder is inside JAX's
    (catches an executable cache that ignores `--compile-cache off`)."""
    before = jax.config.jax_enable_compilation_cache, jax.config.jax_compilation_cache_dir
    try:
        jax.config.update("jax_compilation_cache_dir", str(tmp_path))
        jax.config.update("jax_enable_compilation_cache", True)
        assert programs.cache_folder() == tmp_path / programs.FOLDER
        jax.config.update("jax_enable_compilation_cache", False)
        assert programs.cache_folder() is None
        program = programs.Program(_double, (jnp.arange(2.0),))
        got, compiled = programs.compile_programs({"double": program})
        assert compiled == ["double"] and programs.load("double", program) is None
        np.testing.assert_array_equal(np.asarray(got["double"](jnp.arange(2.0))), [0.0, 2.0])
        assert not (tmp_path / programs.FOLDER).exists()
    finally:
        jax.config.update("jax_enable_compilation_cache", before[0])
        jax.config.update("jax_compilation_cache_dir", before[1])


def test_a_program_jax_served_is_compiled_again_and_never_stored(cache, monkeypatch, capsys):
    """An executable JAX's persistent cache loaded is never stored (on XLA:CPU it serializes without its kernels,
    and the next process would fail with "Function ... not found"): the program is compiled once more under a new
    name and that one is stored; if JAX served even that, it is used and not stored (catches storing a served
    executable, and a cache left without an entry for good once JAX holds the program)."""
    calls = []

    def served_first(lowered):
        calls.append(lowered)
        return lowered.compile(), len(calls) == 1

    monkeypatch.setattr(programs, "_compile", served_first)
    program = programs.Program(_double, (jnp.arange(4.0),))
    got, compiled = programs.compile_programs({"double": program})
    assert compiled == ["double"] and len(calls) == 2 and programs.entry_path("double", program).exists()
    assert calls[0].as_text() != calls[1].as_text()  # the second module under its own name
    np.testing.assert_array_equal(np.asarray(got["double"](jnp.arange(4.0))), [0.0, 2.0, 4.0, 6.0])

    programs.entry_path("double", program).unlink()
    programs.forget()
    monkeypatch.setattr(programs, "_compile", lambda lowered: (lowered.compile(), True))
    got, compiled = programs.compile_programs({"double": program})
    assert compiled == ["double"] and not programs.entry_path("double", program).exists()
    assert "not stored" in capsys.readouterr().err
    np.testing.assert_array_equal(np.asarray(got["double"](jnp.arange(4.0))), [0.0, 2.0, 4.0, 6.0])


def test_a_process_keeps_its_last_programs_in_memory(cache, monkeypatch):
    """Within a process a compiled or loaded program is served from memory (its entry deleted, the same program comes
    back), another shape is still its own program, and only the last KEPT stay (catches a memory layer keyed on the
    name alone, which would serve a (3,) program for a (5,) argument, one that never hits, and one that grows
    without bound)."""
    monkeypatch.setattr(programs, "KEPT", 2)
    three, five, seven = (programs.Program(_double, (jnp.arange(float(n)),)) for n in (3, 5, 7))
    got, _ = programs.compile_programs({"double": three})
    programs.entry_path("double", three).unlink()
    assert programs.load("double", three) is got["double"]
    assert programs.load("double", five) is None
    for p in (five, seven):
        programs.compile_programs({"double": p})
        programs.entry_path("double", p).unlink()
    assert programs.load("double", three) is None  # the least recently used, dropped
    np.testing.assert_array_equal(np.asarray(programs.load("double", seven)(jnp.arange(7.0))), 2.0 * np.arange(7))


def _triple(x):
    return 3.0 * x


def test_entries_of_older_code_are_removed(cache, monkeypatch):
    """Storing a program removes its entries from other source code and keeps its other entries and other
    programs' (catches a cache that grows by one entry per code edit, and a prune that removes live entries)."""
    program, wider = programs.Program(_double, (jnp.arange(3.0),)), programs.Program(_double, (jnp.arange(5.0),))
    other = programs.Program(_triple, (jnp.arange(3.0),))
    monkeypatch.setattr(programs, "source_digest", lambda *where: "a" * 64)
    programs.compile_programs({"double": program, "triple": other})
    old = programs.entry_path("double", program)
    monkeypatch.setattr(programs, "source_digest", lambda *where: "b" * 64)
    programs.compile_programs({"double": program})
    programs.compile_programs({"double": wider})
    kept = {p.name for p in cache.iterdir()}
    assert old.name not in kept and programs.entry_path("double", program).name in kept
    assert programs.entry_path("double", wider).name in kept and len(kept) == 3  # and the old triple, untouched


def _scaled(gain: float, counts: dict):
    """x -> gain * x + n, counting its traces: a closure over `gain` (what `cached_jit`'s closure names)."""
    def scaled(x, n):
        counts["traces"] = counts.get("traces", 0) + 1
        return gain * x + n
    return scaled


def _shifted(x, scale=2.0, shift=0.0):
    """scale * x + shift."""
    return scale * x + shift


def test_cached_jit_loads_in_a_new_process_and_keys_on_its_closure_and_statics(cache):
    """A second `cached_jit` of one function (nothing kept in memory: a new process) loads the executable, traces
    nothing and gives the same values; another closure value or static value is its own program (catches a key
    without the closure, which would serve gain 2's program for gain 3, one without the static arguments, and a
    call's memo without the arguments' shapes or dtypes, and keywords or skipped defaults dropped)."""
    x = jnp.arange(4.0)
    counts = {}
    first = programs.cached_jit(_scaled(2.0, counts), static_argnums=(1,), closure=2.0)
    np.testing.assert_array_equal(np.asarray(first(x, 1)), 2.0 * np.arange(4) + 1)
    first(x + 1, 1)  # another value, the same signature: compiled once
    assert counts == {"traces": 1} and len(list(cache.glob("*.pkl"))) == 1
    programs.forget()
    counts.clear()
    again = programs.cached_jit(_scaled(2.0, counts), static_argnums=(1,), closure=2.0)
    np.testing.assert_array_equal(np.asarray(again(x, 1)), 2.0 * np.arange(4) + 1)
    assert counts == {}
    other = programs.cached_jit(_scaled(3.0, counts), static_argnums=(1,), closure=3.0)
    np.testing.assert_array_equal(np.asarray(other(x, 1)), 3.0 * np.arange(4) + 1)
    np.testing.assert_array_equal(np.asarray(again(x, 5)), 2.0 * np.arange(4) + 5)
    assert counts == {"traces": 2} and len(list(cache.glob("*.pkl"))) == 3
    np.testing.assert_array_equal(np.asarray(again(x, n=5)), 2.0 * np.arange(4) + 5)  # by keyword: the same program
    assert counts == {"traces": 2}
    shifted = programs.cached_jit(_shifted)  # a keyword after a default it skips
    np.testing.assert_array_equal(np.asarray(shifted(x, shift=1.0)), 2.0 * np.arange(4) + 1)
    np.testing.assert_array_equal(np.asarray(again(jnp.arange(5.0), 1)), 2.0 * np.arange(5) + 1)
    assert np.asarray(again(jnp.arange(4), 1)).dtype == np.float32  # an int argument: its own program
    assert counts == {"traces": 4}


def test_cached_jit_inside_a_trace_and_its_sources(cache, monkeypatch):
    """Called under jit or vmap it traces in place (no entry: a tracer has no executable), and `lower` is jit's; an
    edit to a module named in `sources` is another program (catches a key without the sources' digest: an edited
    compensator's module would load the old code's rollout)."""
    x = jnp.arange(3.0)
    cj = programs.cached_jit(_scaled(2.0, {}), closure=2.0)
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda v: cj(v, 1.0))(x)), 2.0 * np.arange(3) + 1)
    np.testing.assert_array_equal(np.asarray(jax.vmap(cj, (0, None))(x, 1.0)), 2.0 * np.arange(3) + 1)
    assert not list(cache.glob("*.pkl"))
    assert "multiply" in cj.lower(x, 1.0).as_text()
    names = set()
    for digest in ("a" * 64, "b" * 64):
        monkeypatch.setattr(programs, "source_digest", lambda module="auvjax", root=None, d=digest:
                            d if module == "auvjax.evaluation" else "c" * 64)
        programs.cached_jit(_scaled(2.0, {}), closure=2.0, sources=("auvjax.evaluation",))(x, 1.0)
        names |= {p.name.rsplit("-", 2)[0] for p in cache.glob("*.pkl")}
    assert len(names) == 2
