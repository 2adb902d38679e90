"""TD3: soft updates, delayed actor/target steps, target smoothing, gradient clipping, determinism, learning.

Device work is jitted and assertions use numpy: on CPU every eager jnp op would cost a separate compile.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax.buffer import Transition, buffer_add, buffer_init, buffer_sample
from auvjax.networks import DoubleCritic
from auvjax.programs import cached_jit
from auvjax.td3 import (
    TD3Config,
    TD3State,
    clip_grads,
    explore,
    lr_factor,
    policy_apply,
    smoothed_target_action,
    soft_update,
    target_policy_noise,
    td3_init,
    td3_update,
)

OBS, ACT, N = 4, 2, 32
SMALL = TD3Config(actor_hidden=(32, 32), critic_hidden=(32, 32), batch_size=N)

update = cached_jit(td3_update)
init = cached_jit(td3_init, static_argnums=(2, 3))
apply = cached_jit(policy_apply)
critic_apply = jax.jit(lambda cfg, p, o, a: DoubleCritic(cfg.critic_hidden).apply(p, o, a))


def _batch(seed, terminal=None):
    """A random transition batch of size N (numpy, so building it compiles nothing)."""
    rng = np.random.default_rng(seed)
    f = lambda *s: rng.standard_normal(s).astype(np.float32)
    return Transition(
        obs=f(N, OBS),
        action=rng.uniform(-1, 1, (N, ACT)).astype(np.float32),
        reward=f(N),
        next_obs=f(N, OBS),
        terminal=np.zeros(N, np.float32) if terminal is None else terminal,
    )


def _np(tree):
    """Leaves of a pytree as numpy arrays."""
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def _same(a, b):
    """True when two pytrees are bit-identical leaf by leaf."""
    return all(np.array_equal(x, y) for x, y in zip(_np(a), _np(b)))


def _differs_everywhere(a, b):
    """True when every leaf of two pytrees differs somewhere."""
    return all(not np.array_equal(x, y) for x, y in zip(_np(a), _np(b)))


def test_soft_update_formula():
    """soft_update is xi * online + (1 - xi) * target leaf by leaf; xi=0 and xi=1 are exact."""
    rng = np.random.default_rng(0)
    target = {"a": rng.standard_normal((3, 4)).astype(np.float32), "b": {"c": np.arange(5.0, dtype=np.float32)}}
    online = {"a": rng.standard_normal((3, 4)).astype(np.float32), "b": {"c": -2 * np.arange(5.0, dtype=np.float32)}}
    xi = np.float32(0.1)
    out = jax.jit(soft_update)(target, online, xi)
    for t, o, r in zip(_np(target), _np(online), _np(out)):
        np.testing.assert_allclose(r, xi * o + (1 - xi) * t, rtol=1e-6, atol=1e-7)
    assert _same(soft_update(target, online, 0.0), target)
    assert _same(soft_update(target, online, 1.0), online)


def test_init_targets_equal_online_and_actor_near_zero():
    """Targets start as copies, the untrained actor outputs ~0 and the two critics differ."""
    st = init(jax.random.key(0), SMALL, OBS, ACT)
    assert _same(st.target_actor_params, st.actor_params)
    assert _same(st.target_critic_params, st.critic_params)
    assert int(st.step) == 0 and st.step.dtype == jnp.int32
    a = np.asarray(apply(SMALL, st.actor_params, 3 * np.random.default_rng(1).standard_normal((256, OBS))))
    assert a.shape == (256, ACT)
    assert np.abs(a).max() < 0.01  # a compensator starts out as a no-op
    q1, q2 = map(np.asarray, critic_apply(SMALL, st.critic_params, np.ones((N, OBS)), np.ones((N, ACT))))
    assert q1.shape == q2.shape == (N,) and not np.allclose(q1, q2)  # two independent critics


def test_actor_default_init_is_not_a_no_op():
    """actor_init default gives flax's lecun-normal output layer (sbx's start): actions of order 0.1-1 where the
    near-zero init gives ~0, and the hidden layers are the same draw. Catches the flag ignored either way."""
    near = init(jax.random.key(0), SMALL, OBS, ACT)
    default = init(jax.random.key(0), SMALL.replace(actor_init="default"), OBS, ACT)
    obs = 3 * np.random.default_rng(1).standard_normal((256, OBS))
    a = np.asarray(apply(SMALL, default.actor_params, obs))
    assert np.std(a) > 0.1 and np.abs(a).max() < 1.0
    assert np.abs(np.asarray(apply(SMALL, near.actor_params, obs))).max() < 0.01
    hidden = lambda st: {k: v for k, v in st.actor_params["params"].items() if k != "out"}
    assert _same(hidden(near), hidden(default))


@pytest.mark.parametrize("delay", [2, 3])
def test_delayed_actor_and_target_updates(delay):
    """Critic moves every step; actor, its optimiser and targets only every policy_delay-th."""
    cfg = SMALL.replace(policy_delay=delay)
    st = init(jax.random.key(0), SMALL, OBS, ACT)  # init does not depend on the delay: reuse its compile
    for i in range(2 * delay):
        new, m = update(st, _batch(i), jax.random.key(100 + i), cfg)
        assert int(new.step) == i + 1
        assert _differs_everywhere(new.critic_params, st.critic_params)
        assert not _same(new.critic_opt_state, st.critic_opt_state)
        after = (new.actor_params, new.actor_opt_state, new.target_actor_params, new.target_critic_params)
        before = (st.actor_params, st.actor_opt_state, st.target_actor_params, st.target_critic_params)
        if (i + 1) % delay == 0:
            assert _differs_everywhere(new.actor_params, st.actor_params)
            assert _differs_everywhere(new.target_actor_params, st.target_actor_params)
            assert _differs_everywhere(new.target_critic_params, st.target_critic_params)
            assert not _same(new.actor_opt_state, st.actor_opt_state)
            # both targets moved by the soft-update rule towards the freshly updated online nets
            for tgt, old, online in [(new.target_critic_params, st.target_critic_params, new.critic_params),
                                     (new.target_actor_params, st.target_actor_params, new.actor_params)]:
                for x, t, o in zip(_np(tgt), _np(old), _np(online)):
                    np.testing.assert_allclose(x, cfg.xi * o + (1 - cfg.xi) * t, rtol=1e-6, atol=1e-8)
            assert float(m["actor_loss"]) != 0.0
        else:
            assert _same(after, before)
            assert float(m["actor_loss"]) == 0.0
        for v in m.values():
            assert v.shape == () and np.isfinite(float(v))
        st = new


def test_critic_target_and_loss():
    """target_mean, critic_loss and q_mean match a by-hand twin-critic computation with terminals."""
    cfg = SMALL.replace(gamma=0.9)
    st = init(jax.random.key(3), SMALL, OBS, ACT)
    # move the online nets and half-way the targets, so that a mix-up between them would show
    for i in range(2):
        st, _ = update(st, _batch(4 + i), jax.random.key(5 + i), cfg.replace(xi=0.5))
    assert _differs_everywhere(st.target_critic_params, st.critic_params)
    batch = _batch(6, terminal=(np.arange(N) % 2).astype(np.float32))
    key = jax.random.key(7)
    _, m = update(st, batch, key, cfg)
    a2 = jax.jit(smoothed_target_action)(key, cfg, st.target_actor_params, batch.next_obs)
    t1, t2 = map(np.asarray, critic_apply(cfg, st.target_critic_params, batch.next_obs, a2))
    y = batch.reward + 0.9 * (1 - batch.terminal) * np.minimum(t1, t2)
    q1, q2 = map(np.asarray, critic_apply(cfg, st.critic_params, batch.obs, batch.action))
    np.testing.assert_allclose(float(m["target_mean"]), y.mean(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(m["critic_loss"]), ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean(), rtol=1e-5)
    np.testing.assert_allclose(float(m["q_mean"]), 0.5 * (q1.mean() + q2.mean()), rtol=1e-5, atol=1e-6)


def test_target_smoothing_noise():
    """Smoothing noise is clipped to noise_clip, the action to [-1, 1], and its std is policy_noise."""
    st = init(jax.random.key(0), SMALL, OBS, ACT)
    params = jax.tree.map(lambda p: 30.0 * p, st.actor_params)  # a target actor that saturates near +-1
    next_obs = np.random.default_rng(1).standard_normal((4096, OBS)).astype(np.float32)
    base = np.asarray(apply(SMALL, params, next_obs))
    assert np.abs(base).max() > 0.9  # so the bound clip is exercised
    noise_fn = jax.jit(target_policy_noise, static_argnums=2)
    smooth_fn = jax.jit(smoothed_target_action)
    for noise, clip in [(0.2, 0.5), (0.5, 0.1)]:
        cfg = SMALL.replace(policy_noise=noise, noise_clip=clip)
        eps = np.asarray(noise_fn(jax.random.key(2), cfg, base.shape))
        assert np.abs(eps).max() <= clip + 1e-7
        assert np.mean(np.abs(eps) >= clip - 1e-6) > 0.01  # the clip is active, not vacuous
        a = np.asarray(smooth_fn(jax.random.key(2), cfg, params, next_obs))
        assert a.min() >= -1.0 and a.max() <= 1.0
        assert np.abs(a - base).max() <= clip + 1e-6
        np.testing.assert_allclose(a, np.clip(base + eps, -1, 1), atol=1e-6)
    # with a wide clip the noise is plain Gaussian: its std follows policy_noise, independent per sample and dim
    for noise in (0.05, 0.3):
        eps = np.asarray(noise_fn(jax.random.key(3), SMALL.replace(policy_noise=noise, noise_clip=100.0), (20000, ACT)))
        np.testing.assert_allclose(eps.std(), noise, rtol=0.03)
        assert abs(np.corrcoef(eps[:, 0], eps[:, 1])[0, 1]) < 0.05


def test_explore_noise_and_bounds():
    """Exploration noise has std expl_noise and actions stay within [-1, 1]."""
    st = init(jax.random.key(0), SMALL, OBS, ACT)
    obs = np.random.default_rng(1).standard_normal((20000, OBS)).astype(np.float32)
    explore_fn = jax.jit(explore)
    base = np.asarray(apply(SMALL, st.actor_params, obs))
    a = np.asarray(explore_fn(jax.random.key(2), SMALL.replace(expl_noise=0.1), st.actor_params, obs))
    np.testing.assert_allclose((a - base).std(), 0.1, rtol=0.03)
    wide = np.asarray(explore_fn(jax.random.key(2), SMALL.replace(expl_noise=3.0), st.actor_params, obs))
    assert wide.min() == -1.0 and wide.max() == 1.0


def test_clip_grads_bounds_norm_and_is_traceable():
    """clip_grads caps the global norm, keeps the direction, is a no-op at 0 and vmaps over the bound."""
    g = {"w": np.full((3, 4), 2.0, np.float32), "b": np.array([-1.0, 5.0], np.float32)}
    norm = np.sqrt(12 * 4.0 + 26.0)
    clip = jax.jit(clip_grads)
    assert _same(clip(g, 0.0), g)  # 0 disables
    assert _same(clip(g, 2 * norm), g)  # below the bound: untouched
    out = clip(g, 1.5)
    np.testing.assert_allclose(np.sqrt(sum((x**2).sum() for x in _np(out))), 1.5, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(out["w"]), g["w"] * 1.5 / norm, rtol=1e-5)  # direction kept
    norms = jax.jit(jax.vmap(lambda m: jnp.sqrt(sum(jnp.sum(x**2) for x in jax.tree.leaves(clip_grads(g, m))))))(
        np.array([0.0, 0.5, 3.0, 100.0], np.float32))
    np.testing.assert_allclose(np.asarray(norms), [norm, 0.5, 3.0, norm], rtol=1e-5)


def test_grad_clipping_reaches_both_updates():
    """max_grad_norm is wired into both the critic and the actor update."""
    # Adam's per-step scale invariance hides a constant clip factor, but the factor varies between steps, so a
    # tiny bound must change the trajectory of both nets, while a huge bound must leave it bit-identical.
    st0 = init(jax.random.key(0), SMALL, OBS, ACT)

    def run(max_norm):
        st = st0
        for i in range(4):
            st, _ = update(st, _batch(10 + i), jax.random.key(20 + i), SMALL.replace(max_grad_norm=max_norm))
        return st

    free, huge, tiny = run(0.0), run(1e6), run(1e-4)
    assert _same(free.critic_params, huge.critic_params) and _same(free.actor_params, huge.actor_params)
    assert _differs_everywhere(free.critic_params, tiny.critic_params)
    assert _differs_everywhere(free.actor_params, tiny.actor_params)


def test_half_critic_loss_is_the_sum_with_the_critic_clip_doubled():
    """critic_loss half reports half the loss, and its critic follows the sum's with the clip doubled: Adam does not
    see the scale, the clip does (sbx's loss with a clip c is auvjax's with 2c)."""
    # catches half applied to the reported loss only (its critic would follow the sum's at the same clip, bit for
    # bit) and the option ignored (the loss would not halve)
    cfg = SMALL.replace(policy_delay=100)  # no actor step in four updates: the critic's trajectory alone
    st0 = init(jax.random.key(1), cfg, OBS, ACT)

    def run(loss, max_norm):
        st, first = st0, None
        for i in range(4):
            st, m = update(st, _batch(30 + i), jax.random.key(40 + i),
                           cfg.replace(critic_loss=loss, max_grad_norm=max_norm))
            first = float(m["critic_loss"]) if first is None else first
        return st.critic_params, first

    def gap(a, b):
        """The largest difference of two runs' parameters, relative to b's own move from the start, over leaves."""
        return max(np.abs(x - y).max() / np.abs(y - z).max() for x, y, z in zip(_np(a), _np(b), _np(st0.critic_params)))

    # these bounds fall among the four steps' gradient norms (2-10 here), so the clip binds on some steps only;
    # where it binds on every step a clipped gradient has the bound's norm whatever the loss's scale
    for c in (2.0, 3.0, 4.0):
        half, loss_half = run("half", c)
        doubled, loss_sum = run("sum", 2 * c)
        np.testing.assert_allclose(loss_half, 0.5 * loss_sum, rtol=1e-6)
        assert gap(half, doubled) < 0.01  # the same up to Adam's eps, which does see the scale
        assert gap(half, run("sum", c)[0]) > 0.05


def _short_run(seed):
    """Init from `seed` and take three updates with seed-derived noise."""
    k_init, k_run = jax.random.split(jax.random.key(seed))
    st = init(k_init, SMALL, OBS, ACT)
    for i, k in enumerate(jax.random.split(k_run, 3)):
        st, _ = update(st, _batch(i), k, SMALL)
    return st


def test_seed_determinism():
    """Same seed gives bit-identical state; a different seed gives different params."""
    a, b, c = _short_run(0), _short_run(0), _short_run(1)
    assert _same(a, b)
    assert _differs_everywhere(a.actor_params, c.actor_params)
    assert _differs_everywhere(a.critic_params, c.critic_params)


def test_vmapped_population_shares_step_and_traces_lr():
    """A vmapped population with a shared step keeps a real cond and per-member learning rates."""
    lrs = [1e-4, 3e-3]
    keys = jax.random.split(jax.random.key(0), 4)
    members = [init(keys[i], SMALL.replace(critic_lr=lrs[i], actor_lr=lrs[i]), OBS, ACT) for i in range(2)]
    pop = jax.tree.map(lambda *x: np.stack(x), *members)  # the learning rates now live, batched, in the opt states
    pop = pop.replace(step=members[0].step)  # one shared, unbatched step counter
    cfgs = jax.tree.map(lambda x: np.full(2, x, np.float32), SMALL)  # a (trivially) vmapped config
    axes = TD3State(0, 0, 0, 0, 0, 0, None)
    step_fn = jax.vmap(td3_update, in_axes=(axes, None, 0, 0), out_axes=(axes, 0))
    batch = _batch(1)
    traced = jax.jit(step_fn).trace(pop, batch, keys[2:], cfgs)  # one trace, read and then run
    assert "cond" in str(traced.jaxpr)  # the predicate stayed unbatched
    new, m = traced.lower().compile()(pop, batch, keys[2:], cfgs)
    assert new.step.shape == () and int(new.step) == 1 and m["critic_loss"].shape == (2,)
    for i in range(2):  # each member matches its own un-vmapped run with its own learning rate
        ref, _ = update(members[i], batch, keys[2 + i], SMALL.replace(critic_lr=lrs[i], actor_lr=lrs[i]))
        for x, y in zip(_np(ref.critic_params), _np(new.critic_params)):
            np.testing.assert_allclose(x, y[i], rtol=1e-5, atol=1e-6)
        assert _same(ref.actor_params, jax.tree.map(lambda x: x[i], new.actor_params))
    # the traced learning rates took effect: the larger one moved the params ~30x as far
    bias = lambda s, i: np.asarray(s.critic_params["params"]["ensemble"]["out"]["bias"][i])
    d = [np.abs(bias(new, i) - bias(pop, i)).max() for i in range(2)]
    assert d[1] > 10 * d[0]


def _bandit_run(key, x, a, r, grid, cfg):
    """TD3 trained on the terminal transitions (x, a, r) for 2000 updates: its policy on `grid` before and after,
    and the critic loss of each update."""
    n_updates = 2000
    k_init, k_run = jax.random.split(key)
    buf = buffer_add(buffer_init(x.shape[0], 1, 1), x, a, r, x, jnp.ones(x.shape[0]))
    st = td3_init(k_init, cfg, 1, 1)
    untrained = policy_apply(cfg, st.actor_params, grid)[:, 0]

    def body(st, k):
        k1, k2 = jax.random.split(k)
        return td3_update(st, buffer_sample(buf, k1, cfg.batch_size), k2, cfg)

    st, metrics = jax.lax.scan(body, st, jax.random.split(k_run, n_updates))
    return untrained, policy_apply(cfg, st.actor_params, grid)[:, 0], metrics["critic_loss"]


def test_learns_contextual_bandit_optimum():
    """obs x ~ U(-1, 1), reward -(x + 2a + c)^2, terminal: the optimal policy is a*(x) = -(x + c) / 2."""
    c, n = 0.3, 4096
    cfg = TD3Config(actor_hidden=(64, 64), critic_hidden=(64, 64), batch_size=128, actor_lr=5e-3, critic_lr=5e-3)
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    a = rng.uniform(-1, 1, (n, 1)).astype(np.float32)  # off-policy data from a uniform behaviour policy
    r = -((x[:, 0] + 2 * a[:, 0] + c) ** 2)
    grid = np.linspace(-0.9, 0.9, 19, dtype=np.float32)[:, None]
    untrained, learned, loss = map(np.asarray, cached_jit(_bandit_run)(jax.random.key(0), x, a, r, grid, cfg))
    optimum = -(grid[:, 0] + c) / 2
    err = np.abs(learned - optimum)
    assert np.abs(untrained - optimum).max() > 0.5
    assert err.max() < 0.1, err
    assert err.mean() < 0.05, err
    assert loss[-200:].mean() < 0.01


PICKS = {"q1": lambda q1, q2: q1, "q2": lambda q1, q2: q2, "min": jnp.minimum}


@pytest.mark.parametrize("actor_q", ["q1", "min"])
def test_actor_gradient_is_that_of_the_chosen_q_of_the_updated_critic(actor_q):
    """The actor's gradient is exactly d/dtheta -mean Q(s, pi(s)) under the critic of this very step, with Q = Q1
    (TD3 as published) or min(Q1, Q2) (`actor_q`).

    Adam's first moment after one step from zero is (1 - b1) * g, so the optimiser state exposes g itself. Catches
    an actor loss on the wrong critic (Q2, or Q1 where min was asked and the other way round), or on the critic
    from before this step's update (critic_lr is large so the two critics differ clearly).
    """
    cfg = SMALL.replace(policy_delay=1, critic_lr=0.05, actor_q=actor_q)
    st = td3_init(jax.random.key(4), cfg, OBS, ACT)
    batch = _batch(7)
    new, _ = update(st, batch, jax.random.key(5), cfg)

    def loss(params, critic_params, pick):
        q1, q2 = DoubleCritic(cfg.critic_hidden).apply(critic_params, batch.obs, policy_apply(cfg, params, batch.obs))
        return -jnp.mean(PICKS[pick](q1, q2))

    grad = jax.jit(jax.grad(loss), static_argnums=2)
    mu = new.actor_opt_state.inner_state[0].mu
    expected = grad(st.actor_params, new.critic_params, actor_q)
    for m, g in zip(_np(mu), _np(expected)):
        np.testing.assert_allclose(m, 0.1 * g, rtol=2e-4, atol=1e-9)
    wrong = {name: (new.critic_params, name) for name in PICKS if name != actor_q}
    wrong["pre-update critic"] = (st.critic_params, actor_q)
    for name, (critic_params, pick) in wrong.items():
        other = grad(st.actor_params, critic_params, pick)
        gap = max(np.max(np.abs(0.1 * o - m)) / (np.max(np.abs(m)) + 1e-12) for m, o in zip(_np(mu), _np(other)))
        assert gap > 1e-2, name


def test_critic_target_every_step():
    """With target_update critic-every-step the target critic follows the soft rule after every critic step, the
    target actor only with the actor. Catches the flag ignored (target critic still on the delay) or the target
    actor moved on critic-only steps."""
    cfg = SMALL.replace(policy_delay=2, target_update="critic-every-step")
    st = init(jax.random.key(0), SMALL, OBS, ACT)
    for i in range(2):
        new, _ = update(st, _batch(i), jax.random.key(100 + i), cfg)
        for x, t, o in zip(_np(new.target_critic_params), _np(st.target_critic_params), _np(new.critic_params)):
            np.testing.assert_allclose(x, cfg.xi * o + (1 - cfg.xi) * t, rtol=1e-6, atol=1e-8)
        assert _differs_everywhere(new.target_critic_params, st.target_critic_params)
        assert _same(new.target_actor_params, st.target_actor_params) == (i == 0)
        st = new


def test_both_targets_every_step_in_sbx_order():
    """With target_update every-step both targets follow the soft rule after every critic step, the target actor
    toward the actor as it was BEFORE that step's actor update (sbx's order). Catches the flag ignored for the
    actor (its target then moves only on actor steps, toward the updated actor) and the target actor moved twice
    or toward the updated actor on actor steps."""
    cfg = SMALL.replace(policy_delay=2, target_update="every-step")
    st = init(jax.random.key(0), SMALL, OBS, ACT)
    soft = lambda t, o: [cfg.xi * b + (1 - cfg.xi) * a for a, b in zip(_np(t), _np(o))]
    for i in range(3):
        new, _ = update(st, _batch(i), jax.random.key(100 + i), cfg)
        for x, want in zip(_np(new.target_critic_params), soft(st.target_critic_params, new.critic_params)):
            np.testing.assert_allclose(x, want, rtol=1e-6, atol=1e-8)
        for x, want in zip(_np(new.target_actor_params), soft(st.target_actor_params, st.actor_params)):
            np.testing.assert_allclose(x, want, rtol=1e-6, atol=1e-8)
        if i == 1:  # the actor step: toward the updated actor would be another target
            assert _differs_everywhere(new.actor_params, st.actor_params)
        if i == 2:  # the actor moved at step 1, so its target moves on this critic-only step
            assert _differs_everywhere(new.target_actor_params, st.target_actor_params)
        st = new


def test_critic_layer_norm():
    """critic_layer_norm puts a LayerNorm (one scale and bias per unit and critic) after every hidden layer of both
    critics, and an update with it stays finite. Catches the flag not reaching the critic."""
    cfg = SMALL.replace(critic_layer_norm=True)
    st = init(jax.random.key(0), cfg, OBS, ACT)
    names = set(st.critic_params["params"]["ensemble"])
    assert {"norm_0", "norm_1"} <= names and "norm_0" not in init(jax.random.key(0), SMALL, OBS, ACT).critic_params[
        "params"]["ensemble"]
    assert st.critic_params["params"]["ensemble"]["norm_0"]["scale"].shape == (2, 32)
    new, m = update(st, _batch(0), jax.random.key(1), cfg)
    assert np.isfinite(float(m["critic_loss"])) and _differs_everywhere(new.critic_params, st.critic_params)


def test_non_finite_updates_never_reach_the_parameters():
    """A batch with a NaN reward skips the critic step; one with a NaN observation skips both steps.

    Catches a clip_grads-only guard (a NaN norm fails its test and passes through) and a dropped skip.
    """
    cfg = SMALL.replace(policy_delay=1)
    st = init(jax.random.key(0), SMALL, OBS, ACT)
    bad_reward = _batch(1)
    bad_reward.reward[3] = np.nan
    new, m = update(st, bad_reward, jax.random.key(1), cfg)
    assert float(m["skipped"]) == 1.0
    assert _same(new.critic_params, st.critic_params) and _same(new.critic_opt_state, st.critic_opt_state)
    assert _differs_everywhere(new.actor_params, st.actor_params)  # the actor's loss is finite: it still learns
    bad_obs = _batch(2)
    bad_obs.obs[0, 1] = np.inf
    new, m = update(st, bad_obs, jax.random.key(1), cfg)
    assert float(m["skipped"]) == 2.0
    assert _same(new.critic_params, st.critic_params) and _same(new.actor_params, st.actor_params)
    assert _same(new.actor_opt_state, st.actor_opt_state)
    assert all(np.all(np.isfinite(x)) for x in _np((new.target_actor_params, new.target_critic_params)))
    _, m = update(st, _batch(3), jax.random.key(1), cfg)
    assert float(m["skipped"]) == 0.0


def test_lr_factor_schedules():
    """1 at the start, lr_final at the end, the linear and cosine shapes between; the constant schedule is 1.

    Catches a schedule run backwards (0 -> lr_final at the start), lr_final ignored, or linear and cosine swapped."""
    factor = jax.jit(lr_factor)
    for f in (0.0, 0.1):
        lin, cos = SMALL.replace(lr_schedule="linear", lr_final=f), SMALL.replace(lr_schedule="cosine", lr_final=f)
        for p, want_lin, want_cos in ((0.0, 1.0, 1.0), (0.25, 0.75, (1 + np.cos(np.pi / 4)) / 2), (0.5, 0.5, 0.5),
                                      (1.0, 0.0, 0.0), (1.5, 0.0, 0.0)):
            np.testing.assert_allclose(float(factor(lin, p)), f + (1 - f) * want_lin, rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(float(factor(cos, p)), f + (1 - f) * want_cos, rtol=1e-6, atol=1e-7)
    assert float(factor(SMALL, 0.9)) == 1.0 and SMALL.lr_schedule == "constant"


def test_lr_schedule_scales_both_steps_exactly():
    """A decaying schedule moves the critic and the actor by lr_factor times the constant schedule's step, the Adam
    moments untouched; at the end with lr_final 0 neither moves; at the start it is the constant step bit for bit.
    (The actor is checked with the critic's rate at 0, so its gradient does not depend on the critic's step.)

    Catches the factor applied to one network only, to the gradients (Adam would normalise it away) instead of the
    step, or to the optimiser state."""
    batch, key = _batch(4), jax.random.key(5)
    for net, cfg in (("critic", SMALL.replace(policy_delay=1000)), ("actor", SMALL.replace(policy_delay=1,
                                                                                          critic_lr=0.0))):
        st = init(jax.random.key(0), cfg, OBS, ACT)
        lin = cfg.replace(lr_schedule="linear")
        const, _ = update(st, batch, key, cfg)
        assert _differs_everywhere(getattr(const, f"{net}_params"), getattr(st, f"{net}_params"))
        start, _ = update(st, batch, key, lin, 0.0)
        assert _same(start, const)
        for progress in (0.75, 1.0):
            new, _ = update(st, batch, key, lin, progress)
            assert _same(getattr(new, f"{net}_opt_state"), getattr(const, f"{net}_opt_state"))
            for p0, p1, p in zip(_np(getattr(st, f"{net}_params")), _np(getattr(const, f"{net}_params")),
                                 _np(getattr(new, f"{net}_params"))):
                np.testing.assert_allclose(p - p0, (1.0 - progress) * (p1 - p0), rtol=1e-4, atol=1e-8)
        assert _same(new.critic_params, st.critic_params) and _same(new.actor_params, st.actor_params)
