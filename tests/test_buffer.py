"""Replay buffer: wrap-around writes, size/ptr bookkeeping, sampling from the filled part, masked adds.

Data is built with numpy and buffer calls are jitted: on CPU every eager jnp op would cost a separate compile.
"""
import jax
import numpy as np

from auvjax.buffer import buffer_add, buffer_init, buffer_sample

OBS, ACT = 3, 2
add = jax.jit(buffer_add)
init = jax.jit(buffer_init, static_argnums=(0, 1, 2))


def _batch(start, n):
    """n transitions whose every field encodes its global index start..start+n-1."""
    i = np.arange(start, start + n, dtype=np.float32)
    return dict(
        obs=np.stack([i, i + 0.1, i + 0.2], -1),
        action=np.stack([-i, -i - 0.5], -1),
        reward=i * 10.0,
        next_obs=np.stack([i + 1, i + 1.1, i + 1.2], -1),
        terminal=(i % 2).astype(np.float32),
    )


def test_wraparound_rows_size_ptr():
    """Adding more than C transitions keeps the last C at row index % C; size caps, ptr wraps."""
    cap, n = 8, 3
    buf = init(cap, OBS, ACT)
    total = 0
    for _ in range(5):  # 15 transitions > capacity 8
        buf = add(buf, **_batch(total, n))
        total += n
        assert int(buf.size) == min(total, cap)
        assert int(buf.ptr) == total % cap
    # global index g lives at row g % cap; the rows hold exactly the last `cap` transitions
    expected = np.zeros(cap)
    for g in range(total - cap, total):
        expected[g % cap] = g
    np.testing.assert_array_equal(np.asarray(buf.reward), expected * 10.0)
    np.testing.assert_array_equal(np.asarray(buf.obs[:, 0]), expected)
    np.testing.assert_array_equal(np.asarray(buf.action[:, 1]), -expected - 0.5)
    np.testing.assert_array_equal(np.asarray(buf.next_obs[:, 0]), expected + 1)
    np.testing.assert_array_equal(np.asarray(buf.terminal), expected % 2)


def test_full_capacity_batch_wraps():
    """A batch of exactly C rows starting mid-buffer wraps around correctly."""
    cap = 5
    buf = add(init(cap, OBS, ACT), **_batch(0, 3))
    buf = add(buf, **_batch(3, cap))  # a batch of exactly C starting at ptr=3
    assert int(buf.size) == cap and int(buf.ptr) == 3
    np.testing.assert_array_equal(np.asarray(buf.reward), np.array([5, 6, 7, 3, 4]) * 10.0)


def test_sampling_only_from_filled_rows():
    """A half-filled buffer is sampled only (and fully) from its written rows."""
    cap = 64
    buf = add(init(cap, OBS, ACT), **_batch(1, cap // 2))  # rewards 10..320, rest of rows are 0
    batch = jax.jit(buffer_sample, static_argnums=2)(buf, jax.random.key(0), 20000)
    r = np.asarray(batch.reward)
    assert r.shape == (20000,) and batch.obs.shape == (20000, OBS) and batch.action.shape == (20000, ACT)
    assert np.all(r >= 10.0), "sampled an unfilled row"
    written = set((np.arange(1, cap // 2 + 1) * 10.0).tolist())
    assert set(r.tolist()) == written  # every written row is reachable, nothing else is
    # rows stay consistent across fields
    np.testing.assert_array_equal(np.asarray(batch.obs[:, 0]) * 10.0, r)
    np.testing.assert_array_equal(np.asarray(batch.next_obs[:, 0]), np.asarray(batch.obs[:, 0]) + 1)


def test_invalid_rows_never_enter():
    """Masked NaN rows are never written and do not advance ptr/size; valid rows keep their order."""
    cap, n = 6, 4
    buf = init(cap, OBS, ACT)
    total_valid = []
    for k in range(4):
        b = _batch(100 * k, n)
        valid = np.array([True, False, True, False]) if k % 2 == 0 else np.array([False, False, False, True])
        bad = ~valid
        b = {name: np.where(bad.reshape((-1,) + (1,) * (v.ndim - 1)), np.nan, v) for name, v in b.items()}
        buf = add(buf, **b, valid=valid)
        total_valid += [100 * k + j for j in range(n) if bool(valid[j])]
        assert int(buf.size) == min(len(total_valid), cap)
        assert int(buf.ptr) == len(total_valid) % cap
    for leaf in (buf.obs, buf.action, buf.reward, buf.next_obs, buf.terminal):
        assert np.all(np.isfinite(np.asarray(leaf))), "a masked NaN row entered the buffer"
    # valid rows were compacted in order: global valid index v sits at row v % cap
    expected = np.zeros(cap)
    for v, g in enumerate(total_valid):
        expected[v % cap] = g
    np.testing.assert_array_equal(np.asarray(buf.reward), expected * 10.0)


def test_all_invalid_is_noop():
    """An all-invalid batch leaves the buffer bit-identical."""
    buf = add(init(4, OBS, ACT), **_batch(1, 2))
    b = {k: np.full_like(v, np.nan) for k, v in _batch(7, 3).items()}
    new = add(buf, **b, valid=np.zeros(3, bool))
    for a, c in zip(jax.tree.leaves(buf), jax.tree.leaves(new)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
