"""n-step returns: the window against a direct reference, the trainer's buffer against its one-step twin, the critic
target's discount, and a resume that restores the window.

Each test names the one-line mistakes it exists to catch.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import checkpoint, td3
from auvjax.buffer import Transition
from auvjax.nstep import window_init, window_push
from auvjax.programs import cached_jit
from auvjax.train import run
from auvjax.trainer import make_trainer

# one program each, not hundreds of eager ones
update = cached_jit(td3.td3_update)
push = jax.jit(window_push)
init = cached_jit(td3.td3_init, static_argnums=(2, 3))


def _reference(rewards, ended, valid, terminated, n, gamma):
    """{(t, env): (ret, last step, discount, terminal)} of every n-step transition, computed step by step."""
    steps, envs = rewards.shape
    out = {}
    for e in range(envs):
        for t in range(steps):
            if not valid[t, e]:
                continue
            ret = 0.0
            for m in range(1, n + 1):
                s = t + m - 1
                if s >= steps or not valid[s, e]:
                    break  # cannot be completed: dropped
                ret += gamma ** (m - 1) * rewards[s, e]
                if m == n or ended[s, e]:
                    out[(t, e)] = (ret, s, gamma ** m, float(terminated[s, e]))
                    break
    return out


@pytest.mark.parametrize("n", [2, 3, 5])
def test_the_window_emits_exactly_the_reference_transitions(n):
    """Random rewards, episode ends and unstored steps over 4 environments: every emitted transition is the
    reference's, none is missing. Catches gamma^(m-1) for gamma^m as the discount, a window that does not flush at
    an episode's end (or flushes into the next episode), a step that is not stored leaving its pending rows live,
    and an off-by-one in n (emitting at age n - 1)."""
    rng = np.random.default_rng(n)
    steps, envs, gamma = 40, 4, 0.9
    rewards = rng.normal(size=(steps, envs))
    terminated = rng.random((steps, envs)) < 0.05
    ended = terminated | (rng.random((steps, envs)) < 0.08)
    valid = rng.random((steps, envs)) > 0.05
    win = window_init(n, envs, 1, 1, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    got = {}
    for t in range(steps):
        obs = np.full((envs, 1), float(t))  # the start step
        action = np.arange(envs, dtype=float)[:, None]  # the environment
        win, rows, leave = push(
            win, jnp.asarray(obs, win.obs.dtype), jnp.asarray(action, win.obs.dtype), jnp.asarray(rewards[t]),
            jnp.full((envs, 1), float(t), win.obs.dtype), jnp.asarray(terminated[t]), jnp.asarray(ended[t]),
            jnp.asarray(valid[t]), gamma)
        for i in np.flatnonzero(np.asarray(leave)):
            key = (int(rows.obs[i, 0]), int(rows.action[i, 0]))
            assert key not in got, f"{key} emitted twice"
            got[key] = (float(rows.reward[i]), int(rows.next_obs[i, 0]), float(rows.discount[i]),
                        float(rows.terminal[i]))
            assert int(rows.step_next_obs[i, 0]) == key[0]  # the one-step next observation: next_obs of the start
    want = _reference(rewards, ended, valid, terminated, n, gamma)
    assert got.keys() == want.keys()
    for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=1e-5, atol=1e-5, err_msg=str(k))


def _warmup_buffer(cfg, n_step):
    """The buffer after one chunk entirely inside the warm-up (no updates: the same actions whatever n_step)."""
    cfg = cfg.replace(n_step=n_step, warmup_steps=cfg.total_steps)
    trainer = make_trainer(cfg)
    state, _ = cached_jit(trainer.chunk)(cached_jit(trainer.init)(jax.random.key(5), cfg), cfg)
    return jax.device_get(state.buffer), cfg


def test_the_trainer_stores_the_n_step_sums_of_its_one_step_transitions(tiny_cfg):
    """During the warm-up the actions do not depend on the agent, so the 3-step run steps the same environments as
    the 1-step run: each of its rows is the discounted sum of three consecutive 1-step rows of one environment
    (fewer at the episode's end), bootstrapping from the third one's next observation with gamma^m, and keeps the
    first one's next observation for CAPS. Catches the trainer passing `terminated` for `ended` (no flush at the time
    limit), a dropped discount column, rewards summed across environments, and CAPS's temporal term handed the
    n-step next observation."""
    one, cfg = _warmup_buffer(tiny_cfg, 1)
    three, _ = _warmup_buffer(tiny_cfg, 3)
    n_envs, ep, gamma = cfg.num_envs, cfg.env.episode_steps, cfg.td3.gamma
    steps = cfg.chunk_steps
    assert int(one.size) == steps * n_envs  # every step stored: rows are step-major, env-minor
    assert int(three.size) == int(one.size)  # every start leaves the window exactly once
    r = one.reward[: steps * n_envs].reshape(steps, n_envs)
    # the two programs may round the simulation differently in the last bit: rows are matched by their start
    start = lambda buf: np.concatenate([buf.obs, buf.action], axis=1)[: int(buf.size)]
    dist = np.abs(start(one)[:, None, :] - start(three)[None, :, :]).max(axis=-1)
    match = dist.argmin(axis=1)
    assert dist.min(axis=1).max() < 1e-4 and len(set(match.tolist())) == len(match)  # one to one
    for t in range(steps):
        m = min(3, ep - t % ep)  # the episode ends at a multiple of ep
        for e in range(n_envs):
            i = match[t * n_envs + e]
            want = sum(gamma ** k * r[t + k, e] for k in range(m))
            np.testing.assert_allclose(three.reward[i], want, rtol=1e-4, atol=1e-6)
            np.testing.assert_allclose(three.discount[i], gamma ** m, rtol=1e-6)
            np.testing.assert_allclose(three.next_obs[i], one.next_obs[(t + m - 1) * n_envs + e], atol=1e-4)
            np.testing.assert_allclose(three.step_next_obs[i], one.next_obs[t * n_envs + e], atol=1e-4)
    assert one.discount is None


def test_the_critic_target_uses_the_batch_discount(tiny_cfg):
    """A batch discount equal to gamma gives TD3's one-step update bit for bit; a discount of 0 makes the target the
    reward. Catches td3_update ignoring `batch.discount` (always gamma) or using it for terminal rows too."""
    cfg = tiny_cfg.td3
    state = init(jax.random.key(0), cfg, 5, 3)
    k = jax.random.split(jax.random.key(1), 5)
    b = Transition(jax.random.normal(k[0], (8, 5)), jnp.tanh(jax.random.normal(k[1], (8, 3))),
                   jax.random.normal(k[2], (8,)), jax.random.normal(k[3], (8, 5)), jnp.zeros(8))
    _, base = update(state, b, k[4], cfg)
    _, same = update(state, b.replace(discount=jnp.full(8, cfg.gamma)), k[4], cfg)
    _, none = update(state, b.replace(discount=jnp.zeros(8)), k[4], cfg)
    assert float(same["target_mean"]) == float(base["target_mean"])
    np.testing.assert_allclose(none["target_mean"], jnp.mean(b.reward), rtol=1e-6)
    assert float(none["target_mean"]) != float(base["target_mean"])


def test_caps_temporal_term_reads_the_one_step_next_observation(tiny_cfg):
    """With `step_next_obs` equal to `obs` the temporal CAPS term is 0 whatever the (n-step) `next_obs`: the actor
    loss is that without the term. Catches CAPS handed the n-step next observation (pi(s_t) against pi(s_t+n))."""
    cfg = tiny_cfg.td3.replace(caps_temporal=1.0, caps_spatial=0.0, policy_delay=1, actor_init="default")
    state = init(jax.random.key(0), cfg, 5, 3)  # flax's default output layer: not a no-op actor
    k = jax.random.split(jax.random.key(2), 5)
    obs = jax.random.normal(k[0], (8, 5))
    b = Transition(obs, jnp.tanh(jax.random.normal(k[1], (8, 3))), jax.random.normal(k[2], (8,)),
                   jax.random.normal(k[3], (8, 5)), jnp.zeros(8), jnp.full(8, cfg.gamma), obs)
    _, with_term = update(state, b, k[4], cfg)
    _, without = update(state, b, k[4], cfg.replace(caps_temporal=0.0))
    _, n_step_next = update(state, b.replace(step_next_obs=None), k[4], cfg)
    np.testing.assert_allclose(with_term["actor_loss"], without["actor_loss"], rtol=1e-6)
    assert float(n_step_next["actor_loss"]) > float(without["actor_loss"]) + 1e-4


class Interrupted(Exception):
    """Stands in for a kill between chunks."""


@pytest.mark.slow
def test_a_resume_mid_episode_restores_the_window(tiny_cfg, tmp_path, monkeypatch):
    """With 3-step returns and a chunk boundary inside an episode, a run killed after its first chunk and resumed
    ends byte-identical to one never interrupted. Catches a window left out of the checkpoint (restored empty)."""
    from auvjax import train

    cfg = tiny_cfg.replace(n_step=3, num_chunks=4)
    assert cfg.chunk_steps % cfg.env.episode_steps  # a chunk ends inside an episode
    whole = tmp_path / "whole"
    run(cfg, whole, seed=2, progress=False)

    def stop(self, metrics):
        raise Interrupted

    cut = tmp_path / "cut"
    with monkeypatch.context() as m:
        m.setattr(train.Progress, "update", stop)
        with pytest.raises(Interrupted):
            run(cfg, cut, seed=2, progress=False)
    restored = checkpoint.restore(cut, make_trainer(cfg).init(jax.random.key(0), cfg))
    assert bool(np.any(np.asarray(restored.window.live)))  # the cut fell inside an episode: rows pending
    run(cfg, cut, seed=2, resume=True, progress=False)
    assert (cut / checkpoint.CHECKPOINT).read_bytes() == (whole / checkpoint.CHECKPOINT).read_bytes()
