"""The unrolled, fenced threefry2x32 (auvjax/threefry.py): JAX's hash and counters, so the same random bits as a
threefry2x32 key, without the CPU's rolled loop; the trainer's default for its own key."""
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import threefry
from auvjax.streams import stream_key
from auvjax.train import preset_config
from auvjax.trainer import make_trainer

ROOT = Path(__file__).resolve().parents[1]

def test_random123_known_answer():
    """hash_2x32 (20 rounds) of the Random123 known-answer vector (catches a wrong rotation, key injection or round
    count), and JAX's own hash agrees."""
    key, count = np.uint32([0x13198A2E, 0x03707344]), np.uint32([0x243F6A88, 0x85A308D3])
    out = jax.jit(threefry.hash_2x32)(key[0], key[1], count[:1], count[1:])
    np.testing.assert_array_equal(np.concatenate([np.asarray(o) for o in out]), np.uint32([0xC4923A9C, 0x483DF7A0]))
    np.testing.assert_array_equal(np.asarray(jax.extend.random.threefry_2x32(key, count)), [0xC4923A9C, 0x483DF7A0])


def _draws(k):
    split = lambda *s: jax.random.key_data(jax.random.split(k, s if s else 2))
    return {"normal": jax.random.normal(k, (4, 3)), "uniform": jax.random.uniform(jax.random.fold_in(k, 5), (7,)),
            "fold_in large": jax.random.normal(jax.random.fold_in(k, 2_000_000_011), ()),
            "split": split(3), "split 2-d": split(2, 3), "split default": split(),
            "randint vmapped": jax.vmap(lambda kk: jax.random.randint(kk, (2,), 0, 1000))(jax.random.split(k, 4)),
            "bits 8": jax.random.bits(k, (5,), jnp.uint8), "bits 16": jax.random.bits(k, (3, 2), jnp.uint16),
            "bits scalar": jax.random.bits(k, (), jnp.uint32), "permutation": jax.random.permutation(k, 10),
            "choice": jax.random.choice(k, 5, (3,), replace=False), "bernoulli": jax.random.bernoulli(k, 0.3, (9,))}


def test_draws_equal_jax_threefry():
    """Every kind of draw the package makes (and some it does not) from an UNROLLED key equals, bit for bit, the
    draw from the threefry2x32 key with the same data, eagerly and under jit (catches counters in the wrong order,
    high and low words swapped, the 32-bit xor of the two words dropped, a fold_in that hashes its data otherwise)."""
    key = jax.random.key(7)
    unrolled = threefry.with_lowering(key, "unrolled")
    assert jax.random.key_impl(unrolled) == jax.random.key_impl(jax.random.key(0, impl=threefry.UNROLLED))
    want = jax.jit(_draws)(key)
    for got in (jax.jit(_draws)(unrolled), _draws(unrolled)):
        for name in want:
            np.testing.assert_array_equal(np.asarray(got[name]), np.asarray(want[name]), err_msg=name)


def test_the_hash_is_unrolled_and_fenced():
    """A draw from an UNROLLED key lowers without a loop and its hash ends in an optimisation barrier; a JAX key's
    keeps the CPU's loop (catches the fence dropped, which lets XLA fuse the float work into the integer hash and
    move results at rounding, and a key that silently stays JAX's). The hash's ops carry its name scope, which
    `experiments/profile_chunk.py` files under RNG by."""
    draw = lambda k: jax.random.normal(k, (5,))
    unrolled = threefry.with_lowering(jax.random.key(1), "unrolled")
    text = jax.jit(draw).lower(unrolled).as_text()
    assert "optimization_barrier" in text and "while" not in text
    assert "threefry2x32_unrolled" in jax.jit(draw).lower(unrolled).as_text(debug_info=True)
    if jax.devices()[0].platform == "cpu":
        assert "while" in jax.jit(draw).lower(threefry.with_lowering(unrolled, "rolled")).as_text()
    with pytest.raises(ValueError, match="threefry must be one of"):
        threefry.with_lowering(unrolled, "fast")


def test_wrap_like_follows_the_template():
    """Raw key data comes back as keys of the template's implementation, concrete or abstract (catches a restore
    that always makes JAX's keys: the trainer's chunk would then retrace and run the rolled loop)."""
    data = jnp.uint32([[1, 2], [3, 4]])
    for lowering in threefry.LOWERINGS:
        template = threefry.with_lowering(jax.random.split(jax.random.key(0)), lowering)
        for t in (template, jax.eval_shape(lambda: template)):
            got = threefry.wrap_like(data, t)
            assert got.dtype == template.dtype
            np.testing.assert_array_equal(np.asarray(jax.random.key_data(got)), np.asarray(data))


def test_key_data_round_trip_keeps_each_implementation():
    """A tree with keys of both implementations and a plain array goes to key data and back: the same values, the
    same key types, from a concrete or an abstract template (catches a key left typed in the saved data, or every
    key coming back as JAX's default one)."""
    tree = {"fry": threefry.with_lowering(jax.random.key(3), "unrolled"), "jax": jax.random.split(jax.random.key(4)),
            "x": jnp.arange(3.0)}
    data = threefry.keys_as_data(tree)
    assert not any(threefry.is_key(v) for v in jax.tree.leaves(data))
    np.testing.assert_array_equal(np.asarray(data["jax"]), np.asarray(jax.random.key_data(tree["jax"])))
    abstract = jax.eval_shape(lambda: tree)
    assert jax.tree.map(lambda x: x.dtype, threefry.keys_as_data(abstract)) == jax.tree.map(lambda x: x.dtype, data)
    for template in (tree, abstract):
        back = threefry.data_as_keys(jax.device_get(data), template)
        assert jax.tree.map(lambda x: x.dtype, back) == jax.tree.map(lambda x: x.dtype, tree)
        for a, b in zip(jax.tree.leaves(threefry.keys_as_data(back)), jax.tree.leaves(data)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


SAME_BITS = """
import dataclasses, json, jax, numpy as np
from auvjax import threefry
from auvjax.programs import cached_jit
from auvjax.streams import stream_key
from auvjax.train import preset_config
from auvjax.trainer import make_trainer
key, states = stream_key(5, "train"), {}
for lowering in threefry.LOWERINGS:
    cfg = dataclasses.replace(preset_config("tiny"), threefry=lowering)
    trainer = make_trainer(cfg)
    state = cached_jit(trainer.chunk)(cached_jit(trainer.init)(key, cfg), cfg)
    states[lowering] = [np.asarray(x) for x in jax.tree.leaves(threefry.keys_as_data(state))]
print(json.dumps(all(np.array_equal(a, b) for a, b in zip(states["unrolled"], states["rolled"]))))
"""


def test_trainer_init_converts_its_key(tiny_cfg):
    """The default's train key is the unrolled one (catches init never converting its key, which keeps the rolled
    loop in every chunk); paths and realistic keep the rolled loop (their committed runs regenerate)."""
    assert tiny_cfg.threefry == "unrolled"
    key = stream_key(5, "train")
    for lowering in threefry.LOWERINGS:
        cfg = dataclasses.replace(tiny_cfg, threefry=lowering)
        state = jax.eval_shape(make_trainer(cfg).init, key, cfg)
        assert state.key.dtype == threefry.with_lowering(key, lowering).dtype
    assert [preset_config(p).threefry for p in ("paper", "paths", "realistic")] == ["unrolled", "rolled", "rolled"]


@pytest.mark.slow
def test_trainer_chunk_same_bits_either_lowering():
    """At XLA's default flags (a fresh process without the suite's fast-compile flags, under which the two fuse
    differently) the tiny trainer's state after a chunk has the same bits with either lowering."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")
    done = subprocess.run([sys.executable, "-c", SAME_BITS], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout) is True
