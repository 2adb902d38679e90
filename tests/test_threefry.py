"""The unrolled threefry lowering on the CPU (auvjax/threefry.py): off by default, registered by `import auvjax`
when $AUVJAX_THREEFRY asks, the same hash (the Random123 known answer) and the same bits as JAX's own rolled loop,
draw for draw."""
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import auvjax
from auvjax import threefry

ROOT = Path(__file__).resolve().parents[1]


def test_off_by_default():
    """Without $AUVJAX_THREEFRY the lowering is JAX's own: a draw's module keeps its while loop (catches the unrolled
    rule turned on by default, which moves every reported figure at float rounding)."""
    assert auvjax.threefry is threefry
    text = jax.jit(lambda k: jax.random.normal(k, (5,))).lower(jax.random.key(0)).as_text()
    assert threefry.UNROLLED == ("while" not in text)
    if os.environ.get(threefry.ENV, "").strip().lower() != "unrolled":
        assert not threefry.UNROLLED and "while" in text


def test_random123_known_answer():
    """threefry2x32 (20 rounds) of the Random123 known-answer vector (catches a lowering that is not the hash)."""
    out = jax.jit(jax.extend.random.threefry_2x32)(np.uint32([0x13198A2E, 0x03707344]),
                                                   np.uint32([0x243F6A88, 0x85A308D3]))
    np.testing.assert_array_equal(np.asarray(out), np.uint32([0xC4923A9C, 0x483DF7A0]))


DRAWS = """
import json, jax, jax.numpy as jnp, numpy as np
import auvjax
k = jax.random.key(7)
f = jax.jit(lambda k: (jax.random.normal(k, (4, 3)), jax.random.uniform(jax.random.fold_in(k, 5), (7,)),
                       jax.random.key_data(jax.random.split(k, 3)),
                       jax.vmap(lambda kk: jax.random.randint(kk, (2,), 0, 1000))(jax.random.split(k, 4))))
print(json.dumps({"draws": [np.asarray(x).astype(np.float64).ravel().tolist() for x in f(k)],
                  "loop": "while" in jax.jit(lambda k: jax.random.normal(k, (5,))).lower(k).as_text()}))
"""


def test_same_bits_as_the_rolled_loop():
    """Normal, uniform, split, fold_in and vmapped randint draws of a fresh process with $AUVJAX_THREEFRY=unrolled
    equal, bit for bit, those of one with JAX's rolled loop, and `import auvjax` is what unrolls them (catches a
    lowering that changes any random stream, and the registration never made)."""
    runs = {}
    for mode in ("rolled", "unrolled"):
        path = str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")
        env = {**os.environ, threefry.ENV: mode, "PYTHONPATH": path}
        proc = subprocess.run([sys.executable, "-c", DRAWS], env=env, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        runs[mode] = json.loads(proc.stdout)
    assert runs["rolled"]["draws"] == runs["unrolled"]["draws"]
    # `import auvjax` registers the unrolled rule when asked; otherwise JAX's loop stays
    assert runs["rolled"]["loop"] and not runs["unrolled"]["loop"]
    here = jax.jit(lambda k: jax.random.normal(k, (4, 3)))(jax.random.key(7))
    np.testing.assert_array_equal(np.asarray(here, np.float64).ravel(), runs["rolled"]["draws"][0])
    assert jnp.asarray(here).dtype == jnp.float32
