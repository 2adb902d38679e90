"""Mutation check: each one-line mistake a tired person makes, applied to a copy of the tree, must fail its test.

    python tests/mutants.py [INDEX | PART ...]

The table lives in tests/mutations/, one module per area of the code (sim, learning, runs, studies); an INDEX is a
position in their concatenation, in that order, and a PART (say `auvjax/programs.py` or `test_resume`) picks every
mutation whose file or test contains it; with neither, all run. Copies the repository (without .venv, runs, .git) to
a temporary folder, applies one mutation at a time, runs the test that exists to catch it (with the copy first on
PYTHONPATH, in the mutants' own compilation cache, `CACHE`) and prints CAUGHT or MISSED. Each named test is of the
quick tier (-m "not slow"), so the quick tests catch every mutation here, except those in SLOW_CATCHERS (end-to-end
CLI runs the quick tier cannot afford; run in the whole suite). Not collected by pytest (it runs one test per
mutation); run it after changing a test or the code a mutation names.
"""
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from mutations import learning, runs, sim, studies

SRC = Path(__file__).resolve().parents[1]
# (file, original text, mutated text, the mistake, the test that must fail), area by area
MUT = sim.MUT + learning.MUT + runs.MUT + studies.MUT
# the mutants' own compilation cache: storing a mutant's program removes the entries of that program's other code,
# which in the suite's cache (tests/conftest.py) would be the tree's own, compiled again by its next run
CACHE = Path(tempfile.gettempdir()) / "auvjax-xla-cache-mutants"
# named tests allowed outside the quick tier: each trains a tiny run end to end (about 4-5 s)
SLOW_CATCHERS = {'tests/test_tensorboard.py::test_train_writes_metrics_jsonl_scalars_to_tensorboard',
                 'tests/test_tensorboard.py::test_sweep_writes_one_run_per_member'}


def main(only: list[str]) -> int:
    """Apply the mutations (all, or those `only` names by index or by a part of their file or test); 1 if any was
    missed."""
    results = []
    for i, (path, old, new, name, test) in enumerate(MUT):
        if only and not any(o == str(i) or (not o.isdigit() and (o in path or o in test)) for o in only):
            continue
        dst = Path(tempfile.mkdtemp(prefix="auvjax-mutant-")) / "tree"
        shutil.copytree(SRC, dst, ignore=shutil.ignore_patterns(".venv*", "runs", ".git", "*.egg-info", "__pycache__"))
        text = (dst / path).read_text()
        if old not in text:
            raise SystemExit(f"mutation {i} ({name}): {old!r} is no longer in {path}; "
                             "update its entry in tests/mutations/")
        (dst / path).write_text(text.replace(old, new))
        env = {**os.environ, "PYTHONPATH": str(dst), "JAX_COMPILATION_CACHE_DIR": str(CACHE),
               "AUVJAX_COMPILE_CACHE": str(CACHE)}
        tier = [] if test in SLOW_CATCHERS else ["-m", "not slow"]
        r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tier, test],
                           cwd=dst, env=env, capture_output=True, text=True)
        shutil.rmtree(dst.parent, ignore_errors=True)
        if r.returncode == 5:  # pytest collected nothing: the test is gone or marked slow
            raise SystemExit(f"mutation {i} ({name}): {test} is not a test of the quick tier (-m 'not slow'); "
                             "update its entry in tests/mutations/")
        caught = r.returncode != 0
        results.append((name, caught))
        print(f"{'CAUGHT' if caught else 'MISSED'}  {name}  ({test})", flush=True)
    print(sum(c for _, c in results), "of", len(results), "caught")
    return int(not all(c for _, c in results))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
