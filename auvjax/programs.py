"""Compiled programs kept whole between processes: the executable cache.

JAX's persistent compilation cache (`cli.use_compile_cache`) skips XLA's compile, but a new process still traces
and lowers every program to find its entry: about 3 s for the `paper` trainer's init and chunk on a 2-core CPU.
This cache stores the compiled executable itself (`jax.experimental.serialize_executable`), keyed on what shapes the
program without tracing it: a name, the arguments' tree structure (which holds every static config field) and
abstract values, the donated arguments, the digest of the code (not the comments or docstrings) of the package's
files its module can reach (`source_digest`), the JAX and jaxlib versions, the backend and its first device,
XLA_FLAGS and the JAX options that change a lowering (the trainer's threefry choice is a static config field, so it
is in the tree). A hit loads the executable in about a second; a miss traces, lowers and compiles (the misses side by
side in threads) and stores the result atomically, removing that program's entries from other source code. It lives
in `executables/` inside the compilation cache folder and is on exactly when that cache is. Within a process the last
`KEPT` executables loaded or compiled stay in memory by their entry's path, so a second run of one config in the same
process (a resume, a notebook, `evaluate` on several runs) loads nothing again.

A program may only depend on its arguments and the package's code that its function's module reaches through
imports (as the trainer's init and chunk do); it runs on the first device. `cached_jit` serves any such function
as a jit (the rollouts, the tests' programs), and keys a closure on the plain values it was built from. Entries
are zlib-compressed Python pickles, like JAX's cache written by this user for this user; an entry that does not
load (truncated, another build) is compiled again and replaced, with a note on stderr.
"""
from __future__ import annotations

import ast
import functools
import hashlib
import inspect
import os
import pickle
import secrets
import sys
import threading
import zlib
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jaxlib

from auvjax import files

FOLDER = "executables"
SOURCE_PREFIX = 12  # an entry's file name carries this much of the source digest, so older code's entries are known
KEPT = 8  # executables kept in memory per process (a trainer's two take a few MB)
COMPRESSION = 6  # zlib level of an entry: 6-8x smaller than the pickle (a rollout's 1.2 MB -> 155 KB, about JAX's
# own entry), a few ms to inflate
# JAX options that change how a program lowers (or what it computes) without showing in its arguments
LOWERING_OPTIONS = ("jax_enable_x64", "jax_default_prng_impl", "jax_threefry_partitionable",
                    "jax_default_matmul_precision", "jax_numpy_rank_promotion")


class Program(NamedTuple):
    """A function, its (concrete or abstract) arguments and the positions it donates."""
    fn: Callable
    args: tuple
    donate_argnums: tuple[int, ...] = ()


def cache_folder() -> Path | None:
    """The executable cache's folder: `executables/` in JAX's compilation cache folder, None when that is off."""
    folder = jax.config.jax_compilation_cache_dir
    if not jax.config.jax_enable_compilation_cache or not folder:
        return None
    return Path(folder) / FOLDER


def _imported(tree: ast.Module) -> set[str]:
    """The package's modules that the `auvjax` imports anywhere in `tree` name (in a function too)."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names if a.name.split(".")[0] == "auvjax")
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "auvjax":
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)  # a submodule, where one is so named
    return names


def _module_file(root: Path, module: str) -> Path | None:
    """The file of the package's submodule `module` (auvjax.x.y: x/y.py or x/y/__init__.py under `root`), None if
    none."""
    parts = module.split(".")[1:]
    return next((p for p in (root.joinpath(*parts).with_suffix(".py"), root.joinpath(*parts, "__init__.py"))
                 if p.is_file()), None)


def _code(tree: ast.Module) -> bytes:
    """What of a module's syntax tree a program can depend on: the tree without its docstrings, dumped without line
    numbers (so a comment, a docstring or a layout edit leaves it as it is)."""
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body
                and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            node.body = body[1:]
    return ast.dump(tree).encode()


@functools.lru_cache(maxsize=None)
def _parsed(source: bytes) -> tuple[bytes, frozenset[str]]:
    """(SHA-256 of `_code`, the `auvjax` modules imported) of one file's source, parsed once per process (every
    module's digest shares its files')."""
    tree = ast.parse(source)
    names = frozenset(_imported(tree))
    return hashlib.sha256(_code(tree)).digest(), names


@functools.lru_cache(maxsize=None)
def source_digest(module: str = "auvjax", root: str | None = None) -> str:
    """SHA-256 (path and code, `_code`) of the package's Python files that `module` can reach (its own and, through
    the package's imports written anywhere in them, theirs) and of the package's __init__ (not of what it imports).
    So an edit to a file a program cannot reach (the CLIs, the reports, the checkpoints), or to a comment or a
    docstring anywhere, keeps its entries; any other edit misses them. For the package itself: every file of the
    package; for a module outside it (a test's function), that module's file as well. `root`: the package's folder
    (default: this one's)."""
    base = Path(__file__).resolve().parent if root is None else Path(root)
    start = _module_file(base, module) if module.startswith("auvjax.") else None
    code = {}
    if start is None:
        code = {path: _parsed(path.read_bytes())[0] for path in base.rglob("*.py")}
    else:
        todo = [start, base / "__init__.py"]  # __init__ runs on every import of the package (its lazy imports
        while todo:  # serve no program)
            path = todo.pop()
            if path not in code:
                code[path], names = _parsed(path.read_bytes())
                if path != base / "__init__.py":
                    todo += [f for f in (_module_file(base, n) for n in names) if f is not None]
    h = hashlib.sha256()
    for path in sorted(code):
        h.update(str(path.relative_to(base)).encode() + b"\0" + code[path] + b"\0")
    outside = getattr(sys.modules.get(module), "__file__", None) if module.split(".")[0] != "auvjax" else None
    if outside is not None and outside.endswith(".py"):  # a test's module: its own code too
        h.update(module.encode() + b"\0" + _parsed(Path(outside).read_bytes())[0] + b"\0")
    return h.hexdigest()


def program_source(program: Program) -> str:
    """`source_digest` of the module that defines the program's function."""
    return source_digest(getattr(program.fn, "__module__", None) or "")


def _abstract(leaf) -> str:
    if isinstance(leaf, jax.ShapeDtypeStruct):
        return f"{'~' if leaf.weak_type else ''}{leaf.dtype}{list(leaf.shape)}"
    return str(jax.typeof(leaf))


def _aval_key(leaf) -> tuple:
    """What of an argument shapes its program, read without building its abstract value (a call's memo key: a
    twentieth of `_abstract`'s time)."""
    return type(leaf), getattr(leaf, "shape", None), getattr(leaf, "dtype", None), getattr(leaf, "weak_type", None)


def program_key(name: str, program: Program) -> str:
    """The cache key of `program` under `name` (hex SHA-256; see the module docstring for what goes in)."""
    leaves, tree = jax.tree.flatten(program.args)
    device = jax.devices()[0]
    parts = [name, repr(tree), ",".join(map(_abstract, leaves)), repr(tuple(program.donate_argnums)),
             program_source(program), jax.__version__, jaxlib.__version__,
             device.platform, device.device_kind, device.client.platform_version, str(len(jax.devices())),
             os.environ.get("XLA_FLAGS", "")] \
        + [repr(getattr(jax.config, o, None)) for o in LOWERING_OPTIONS]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def entry_path(name: str, program: Program) -> Path | None:
    """Where `program`'s entry lives (None with the cache off)."""
    folder = cache_folder()
    if folder is None:
        return None
    return folder / f"{name}-{program_source(program)[:SOURCE_PREFIX]}-{program_key(name, program)}.pkl"


def load(name: str, program: Program):
    """`program` loaded from the executable cache as a `jax.stages.Compiled`, or None (a miss, or the cache off)."""
    return _load(entry_path(name, program))


_kept: OrderedDict = OrderedDict()  # entry path -> its executable, least recently used first
_kept_lock = threading.Lock()


def _keep(path: Path | None, compiled) -> None:
    """Keep `compiled` in memory under its entry's path, dropping the least recently used beyond KEPT."""
    if path is None:
        return
    with _kept_lock:
        _kept[path] = compiled
        _kept.move_to_end(path)
        while len(_kept) > KEPT:
            _kept.popitem(last=False)


def forget() -> None:
    """Drop the executables kept in memory (their entries stay on disk): what a new process starts with."""
    with _kept_lock:
        _kept.clear()


def _load(path: Path | None):
    from jax.experimental import serialize_executable

    if path is None:
        return None
    with _kept_lock:
        if path in _kept:
            _kept.move_to_end(path)
            return _kept[path]
    try:
        blob, in_tree, out_tree = pickle.loads(zlib.decompress(path.read_bytes()))
        loaded = serialize_executable.deserialize_and_load(blob, in_tree, out_tree,
                                                           execution_devices=jax.devices()[:1])
        _keep(path, loaded)
        return loaded
    except FileNotFoundError:
        return None
    except Exception as err:  # noqa: BLE001 - any unreadable entry is only a miss
        print(f"auvjax: note: executable cache entry {path.name} did not load ({type(err).__name__}); "
              "compiling again", file=sys.stderr)
        return None


def _store(path: Path, compiled) -> None:
    from jax.experimental import serialize_executable

    try:
        blob, in_tree, out_tree = serialize_executable.serialize(compiled)
        files.write_bytes(files.ensure_dir(path.parent) / path.name,
                          zlib.compress(pickle.dumps((blob, in_tree, out_tree)), COMPRESSION))
    except (OSError, files.OutputError, ValueError) as err:  # a full disk or a program that cannot serialize
        print(f"auvjax: note: executable cache entry {path.name} not written ({err})", file=sys.stderr)
        return
    _prune(path)


def _prune(path: Path) -> None:
    """Remove the entries of `path`'s program stored by other source code (they can never load again)."""
    name, source = path.name.rsplit("-", 2)[:2]
    for other in path.parent.glob(f"{name}-*.pkl"):
        parts = other.name.rsplit("-", 2)
        if len(parts) == 3 and parts[0] == name and parts[1] != source:
            other.unlink(missing_ok=True)


_served = threading.local()  # per compiling thread: did JAX's persistent cache serve the last compile?


def _note_cache_hit(event: str, **_) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _served.hit = True


jax.monitoring.register_event_listener(_note_cache_hit)


def _compile(lowered) -> tuple:
    """(the compiled program, whether JAX's persistent cache served it rather than XLA compiling it)."""
    _served.hit = False
    compiled = lowered.compile()
    return compiled, _served.hit


def _named(fn: Callable, name: str) -> Callable:
    """`fn` under another name: jit names its module after the function, and JAX's cache key hashes the module."""
    def program(*args):
        return fn(*args)

    program.__name__ = program.__qualname__ = name
    return program


def compile_programs(programs: dict[str, Program]) -> tuple[dict, list[str]]:
    """Each program as a `jax.stages.Compiled`, loaded from the executable cache or compiled (and stored there);
    also the names that were compiled. The misses are traced and lowered in turn, then compiled in threads side
    by side (XLA releases the interpreter while it compiles). With the cache off every program is compiled.

    An executable that JAX's persistent cache loaded does not serialize whole on XLA:CPU (a later process would
    fail with "Function ... not found"), so only executables XLA compiled here are stored. To keep JAX's cache
    from serving them, each program's module is named after its entry's path (`<name>_<hash of the path>`, and
    the path holds the key), so JAX holds one only after this cache stored it. Where JAX still serves it (the
    entry was removed or broken since), it is compiled once more under a name of its own and stored."""
    paths = {n: entry_path(n, p) for n, p in programs.items()}
    out = {n: _load(paths[n]) for n in programs}
    missed = [n for n in programs if out[n] is None]

    def lower(n: str, salt: str):
        fn = _named(programs[n].fn, f"{n.replace('-', '_')}_{salt}")
        return jax.jit(fn, donate_argnums=programs[n].donate_argnums).lower(*programs[n].args)

    lowered = {n: lower(n, hashlib.sha256(str(paths[n]).encode()).hexdigest()[:16]) for n in missed}
    with ThreadPoolExecutor(max(1, min(len(missed), os.cpu_count() or 1))) as pool:
        results = dict(zip(missed, pool.map(lambda n: _compile(lowered[n]), missed)))
    for n in missed:
        compiled, served = results[n]
        if paths[n] is not None and served:
            compiled, served = _compile(lower(n, secrets.token_hex(8)))
        out[n] = compiled
        _keep(paths[n], compiled)
        if paths[n] is not None:
            if served:
                print(f"auvjax: note: {n} came from JAX's compilation cache, which cannot be kept whole: not "
                      "stored", file=sys.stderr)
            else:
                _store(paths[n], compiled)
    return out, missed


def cached_jit(fn: Callable, static_argnums: tuple[int, ...] = (), closure=(), sources: tuple[str, ...] = ()):
    """`jax.jit(fn, static_argnums=...)` whose programs go through the executable cache: a new process that calls
    it with argument shapes (and static values) seen before loads the executable and traces nothing (a small
    program: about a quarter of a trace, lower and JAX-cache load). Each signature compiles once per process.

    `fn` may depend only on its arguments, on `closure` (a hashable whose repr shows its whole value: the configs a
    closure was built from) and on the package's code that its own module and the modules named in `sources`
    reach (`source_digest`); static arguments' reprs must show their whole value too. Called inside a trace (a
    tracer among the arguments) it traces `fn` in place, as a nested jit would; `.lower` is `jax.jit`'s. A closure
    holding anything but plain values (an array, a tracer) cannot be keyed: then it is `jax.jit(fn)` itself."""
    jitted = jax.jit(fn, static_argnums=static_argnums)
    if not all(isinstance(leaf, (bool, int, float, complex, str)) for leaf in jax.tree.leaves(closure)):
        return jitted
    base = f"{fn.__module__}.{fn.__qualname__}".replace("<locals>.", "").replace("<", "").replace(">", "")
    fixed_part = repr(closure) + "".join(source_digest(m) for m in sources)
    memo: dict = {}
    spec = inspect.signature(fn)
    positional = sum(p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) for p in spec.parameters.values())

    def call(*args, **kwargs):
        if kwargs or len(args) < positional:  # keywords and defaults as positions (no keyword-only parameters)
            given = spec.bind(*args, **kwargs)
            given.apply_defaults()
            args = given.args
        statics = tuple(args[i] for i in static_argnums)
        dynamic = tuple(a for i, a in enumerate(args) if i not in static_argnums)
        leaves, tree = jax.tree.flatten(dynamic)
        if any(isinstance(leaf, jax.core.Tracer) for leaf in leaves):
            return jitted(*args)
        signature = (statics, tree, jax.config.jax_enable_x64, tuple(map(_aval_key, leaves)))
        if signature not in memo:
            fixed, count = dict(zip(static_argnums, statics)), len(args)

            def bound(*dyn):
                it = iter(dyn)
                return fn(*(fixed[i] if i in fixed else next(it) for i in range(count)))

            bound.__module__ = fn.__module__  # the source digest is that of fn's module
            extra = fixed_part + repr(statics) if closure or sources or statics else ""
            name = f"{base}.{hashlib.sha256(extra.encode()).hexdigest()[:12]}" if extra else base
            memo[signature] = compile_programs({name: Program(bound, dynamic)})[0][name]
        return memo[signature](*dynamic)

    functools.update_wrapper(call, fn)
    call.lower = jitted.lower
    return call
