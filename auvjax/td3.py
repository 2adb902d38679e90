"""Hand-written TD3 (Fujimoto et al. 2018): twin critics, target policy smoothing, delayed actor/target updates.

Actions are in normalised units: the actor outputs a in [-1, 1]^act_dim (half-range 1) and the environment
scales a to force/torque. `policy_noise`, `noise_clip` and `expl_noise` are therefore fractions of the action
half-range. Everything is functional and jit/vmap-able; the config's traced fields may be vmapped in a sweep.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from flax import struct

from auvjax.buffer import Transition
from auvjax.config import field
from auvjax.networks import Actor, DoubleCritic, QNetwork


@struct.dataclass
class TD3Config:
    """TD3 hyperparameters: network sizes, batch size and policy delay are static; the rest are traced."""

    actor_hidden: tuple = field((256, 256), "actor MLP hidden layer widths", static=True, low=1, high=4096)
    critic_hidden: tuple = field((256, 256), "critic MLP hidden layer widths (each of the two Qs)", static=True,
                                low=1, high=4096)
    batch_size: int = field(256, "minibatch size per update", static=True, low=1, high=1 << 20)
    policy_delay: int = field(2, "critic updates per actor/target update", static=True, low=1, high=1000)
    actor_lr: float = field(5e-3, "actor Adam learning rate", low=0.0, high=1.0)
    critic_lr: float = field(1e-3, "critic Adam learning rate", low=0.0, high=1.0)
    gamma: float = field(0.99, "discount factor", low=0.0, high=1.0)
    xi: float = field(0.005, "soft target update rate: target <- xi*online + (1-xi)*target", low=0.0, high=1.0)
    policy_noise: float = field(0.2, "target smoothing noise std (fraction of action half-range)", low=0.0, high=10.0)
    noise_clip: float = field(0.5, "target smoothing noise clip (fraction of action half-range)", low=0.0, high=10.0)
    expl_noise: float = field(0.1, "exploration noise std (fraction of action half-range)", low=0.0, high=10.0)
    max_grad_norm: float = field(0.0, "global-norm gradient clip for both nets; 0 disables", low=0.0, high=1e6)
    caps_temporal: float = field(0.0, "CAPS temporal smoothness weight: adds lambda_T mean |pi(s) - pi(s')|^2 "
                                 "(s' the stored next observation) to the actor loss; 0 disables", low=0.0, high=1e6)
    caps_spatial: float = field(0.0, "CAPS spatial smoothness weight: adds lambda_S mean |pi(s) - pi(s + sigma "
                                "eps)|^2, eps ~ N(0, I), to the actor loss; 0 disables", low=0.0, high=1e6)
    actor_q: str = field("q1", "critic the actor ascends: q1 (TD3 as published) or min (min(Q1, Q2), as sbx does)",
                         static=True, choices=("q1", "min"))
    target_update: str = field("delayed", "when the targets move: delayed (TD3 as published: both targets on every "
                               "policy_delay-th step, with the actor), critic-every-step (the target critic after "
                               "every critic step, the target actor with the actor) or every-step (both targets "
                               "after every critic step, the target actor toward the actor before that step's actor "
                               "update, as sbx does)", static=True,
                               choices=("delayed", "critic-every-step", "every-step"))
    critic_layer_norm: bool = field(False, "LayerNorm after each hidden layer of both critics", static=True)
    critic_loss: str = field("sum", "the twin critic's loss: sum (MSE(Q1, y) + MSE(Q2, y), TD3 as published) or "
                             "half (half of that, as sbx and SB3 take it: Adam does not see the scale, but the "
                             "gradient clip then acts on a gradient half as large)", static=True,
                             choices=("sum", "half"))
    actor_init: str = field("near-zero", "the actor's output layer at init: near-zero (an untrained compensator is a "
                            "no-op) or default (flax's lecun-normal kernel, as sbx and SB3 start)", static=True,
                            choices=("near-zero", "default"))
    caps_sigma: float = field(0.05, "CAPS spatial perturbation std, in (normalised) observation units", low=0.0,
                              high=1e3)
    lr_schedule: str = field("constant", "both learning rates over the training budget: constant (TD3 as "
                             "published), or decayed from their values at the start to lr_final times them at the "
                             "end, linearly or along a half cosine", static=True,
                             choices=("constant", "linear", "cosine"))
    lr_final: float = field(0.0, "the learning rates at the end of the budget, as a fraction of their values at the "
                            "start (with a decaying lr_schedule)", low=0.0, high=1.0)


@struct.dataclass
class TD3State:
    """Online/target parameters, optimiser states and the number of critic updates done so far."""

    actor_params: dict
    critic_params: dict
    target_actor_params: dict
    target_critic_params: dict
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    step: jax.Array  # int32 scalar: critic updates so far


def _adam(learning_rate) -> optax.GradientTransformation:
    """Adam whose (traceable) learning rate lives in the optimiser state."""
    return optax.inject_hyperparams(optax.adam)(learning_rate=learning_rate)


def _actor(config: TD3Config, actor_params) -> Actor:
    """The actor module matching `actor_params` (action_dim read off the output bias)."""
    return Actor(config.actor_hidden, actor_params["params"]["out"]["bias"].shape[-1])


def _critic(config: TD3Config) -> DoubleCritic:
    """The twin critic module for `config`."""
    return DoubleCritic(config.critic_hidden, config.critic_layer_norm)


def td3_init(key: jax.Array, config: TD3Config, obs_dim: int, act_dim: int) -> TD3State:
    """Fresh online networks, targets equal to them, Adam states with the config's learning rates, step 0.

    The learning rates are stored in the optimiser states here (`optax.inject_hyperparams`), so they may be traced
    or vmapped; `td3_update` reads them from the state, not from its config.
    """
    k_actor, k_critic = jax.random.split(key)
    obs = jnp.zeros((1, obs_dim))
    act = jnp.zeros((1, act_dim))
    actor_params = Actor(config.actor_hidden, act_dim, config.actor_init == "near-zero").init(k_actor, obs)
    critic_params = _critic(config).init(k_critic, obs, act)
    return TD3State(
        actor_params=actor_params,
        critic_params=critic_params,
        target_actor_params=actor_params,
        target_critic_params=critic_params,
        actor_opt_state=_adam(config.actor_lr).init(actor_params),
        critic_opt_state=_adam(config.critic_lr).init(critic_params),
        step=jnp.zeros((), jnp.int32),
    )


def policy_apply(config: TD3Config, actor_params, obs: jax.Array) -> jax.Array:
    """Deterministic action in [-1, 1]^act_dim for obs (..., obs_dim)."""
    return _actor(config, actor_params).apply(actor_params, obs)


def explore(key: jax.Array, config: TD3Config, actor_params, obs: jax.Array) -> jax.Array:
    """Policy action plus N(0, expl_noise^2) per dimension, clipped to [-1, 1]."""
    a = policy_apply(config, actor_params, obs)
    return jnp.clip(a + config.expl_noise * jax.random.normal(key, a.shape, a.dtype), -1.0, 1.0)


def target_policy_noise(key: jax.Array, config: TD3Config, shape) -> jax.Array:
    """Target smoothing noise clip(policy_noise * N(0, 1), -noise_clip, noise_clip), per sample and dimension."""
    eps = config.policy_noise * jax.random.normal(key, shape)
    return jnp.clip(eps, -config.noise_clip, config.noise_clip)


def smoothed_target_action(key: jax.Array, config: TD3Config, target_actor_params, next_obs: jax.Array) -> jax.Array:
    """Target actor's action at next_obs plus `target_policy_noise`, clipped to the action bounds [-1, 1]."""
    a = policy_apply(config, target_actor_params, next_obs)
    return jnp.clip(a + target_policy_noise(key, config, a.shape).astype(a.dtype), -1.0, 1.0)


def soft_update(target, online, xi):
    """Polyak averaging leaf by leaf: xi * online + (1 - xi) * target."""
    return jax.tree.map(lambda t, o: xi * o + (1.0 - xi) * t, target, online)


def lr_factor(config: TD3Config, progress) -> jax.Array:
    """The schedule's multiplier of both learning rates at `progress` (the fraction of the training budget done,
    0 to 1): 1 at the start, `lr_final` at the end; exactly 1 throughout for the constant schedule."""
    p = jnp.clip(jnp.asarray(progress, jnp.float32), 0.0, 1.0)
    if config.lr_schedule == "linear":
        shape = 1.0 - p
    elif config.lr_schedule == "cosine":
        shape = 0.5 * (1.0 + jnp.cos(jnp.pi * p))
    else:
        return jnp.ones((), jnp.float32)
    return config.lr_final + (1.0 - config.lr_final) * shape


def scaled(updates, factor):
    """An optimiser's updates times `factor`: Adam's step is linear in its learning rate, so this is the step at
    `factor` times the rate, with the moment estimates unchanged."""
    return jax.tree.map(lambda u: (factor * u).astype(u.dtype), updates)


def clip_grads(grads, max_norm):
    """Scale grads by min(1, max_norm / global_norm); max_norm <= 0 leaves them untouched (traceable)."""
    norm = optax.tree.norm(grads)
    scale = jnp.where((max_norm > 0) & (norm > max_norm), max_norm / jnp.maximum(norm, 1e-30), 1.0)
    return jax.tree.map(lambda g: (g * scale).astype(g.dtype), grads)


def all_finite(*trees) -> jax.Array:
    """True when every leaf of every tree is finite (a scalar bool, traceable)."""
    leaves = [jnp.all(jnp.isfinite(x)) for t in trees for x in jax.tree.leaves(t)]
    return jnp.all(jnp.stack(leaves))


def keep_if(ok: jax.Array, new, old):
    """`new` where `ok`, else `old`, leaf by leaf: how a non-finite update is kept from the parameters."""
    return jax.tree.map(lambda n, o: jnp.where(ok, n, o), new, old)


def guarded_step(loss, grads, params, opt_state, config: TD3Config, factor=None):
    """One Adam step of `params` on `grads` at the rate stored in `opt_state`, clipped to `max_grad_norm` and times
    the schedule's `factor` (None: the constant schedule, no multiply), kept only when the loss and every gradient
    are finite (`keep_if`; else the parameters and optimiser state stay as they were): (params, opt_state, ok)."""
    ok = all_finite(loss, grads)
    grads = clip_grads(grads, config.max_grad_norm)
    updates, new_opt_state = _adam(opt_state.hyperparams["learning_rate"]).update(grads, opt_state, params)
    updates = updates if factor is None else scaled(updates, factor)
    new_params, new_opt_state = keep_if(ok, (optax.apply_updates(params, updates), new_opt_state), (params, opt_state))
    return new_params, new_opt_state, ok


def caps_actions(config: TD3Config, actor_apply, obs, next_obs, key) -> tuple[jax.Array, jax.Array]:
    """(pi(s), the CAPS penalty) from ONE actor pass over s, s' and s + caps_sigma * eps stacked (eps ~ N(0, I)
    from `key`): the penalty is caps_temporal * mean |pi(s) - pi(s')|^2 + caps_spatial * mean |pi(s) -
    pi(s + caps_sigma * eps)|^2 (CAPS, Mysore et al. 2021)."""
    eps = jax.random.normal(key, obs.shape, obs.dtype)
    a, a_next, a_perturbed = jnp.split(actor_apply(jnp.concatenate([obs, next_obs, obs + config.caps_sigma * eps])),
                                       3)
    temporal = jnp.mean(jnp.sum((a - a_next) ** 2, axis=-1))
    spatial = jnp.mean(jnp.sum((a - a_perturbed) ** 2, axis=-1))
    return a, config.caps_temporal * temporal + config.caps_spatial * spatial


def caps_penalty(config: TD3Config, actor_apply, obs, next_obs, key) -> jax.Array:
    """The CAPS smoothness terms of the actor loss alone (`caps_actions`)."""
    return caps_actions(config, actor_apply, obs, next_obs, key)[1]


def q1_apply(config: TD3Config, critic_params, obs, action) -> jax.Array:
    """Q1 alone from the twin critic's parameters (index 0 of the ensemble axis): half the work of both."""
    q1_params = {"params": jax.tree.map(lambda p: p[0], critic_params["params"]["ensemble"])}
    return QNetwork(config.critic_hidden, config.critic_layer_norm).apply(q1_params, obs, action)


def critic_target(key: jax.Array, config: TD3Config, state: TD3State, batch: Transition) -> jax.Array:
    """y = r + gamma * (1 - terminal) * min(Q1', Q2')(s', smoothed a') of the target networks (gamma^m for an m-step
    batch: `batch.discount`), without gradient."""
    next_action = smoothed_target_action(key, config, state.target_actor_params, batch.next_obs)
    tq1, tq2 = _critic(config).apply(state.target_critic_params, batch.next_obs, next_action)
    discount = config.gamma if batch.discount is None else batch.discount
    return jax.lax.stop_gradient(batch.reward + discount * (1.0 - batch.terminal) * jnp.minimum(tq1, tq2))


def critic_step(config: TD3Config, state: TD3State, batch: Transition, y: jax.Array, factor):
    """The twin critic's `guarded_step` on MSE(Q1, y) + MSE(Q2, y) (half that with `critic_loss` half):
    (params, opt_state, ok, loss, q_mean), q_mean the mean of Q1 and Q2 on the batch before the step."""
    critic = _critic(config)

    def loss_fn(params):
        q1, q2 = critic.apply(params, batch.obs, batch.action)
        loss = jnp.mean((q1 - y) ** 2) + jnp.mean((q2 - y) ** 2)
        return 0.5 * loss if config.critic_loss == "half" else loss, 0.5 * (jnp.mean(q1) + jnp.mean(q2))

    (loss, q_mean), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.critic_params)
    params, opt_state, ok = guarded_step(loss, grads, state.critic_params, state.critic_opt_state, config, factor)
    return params, opt_state, ok, loss, q_mean


def actor_loss(config: TD3Config, actor_params, critic_params, batch: Transition, key: jax.Array) -> jax.Array:
    """-mean Q(s, pi(s)), Q = Q1 or min(Q1, Q2) (`actor_q`), plus the CAPS terms (`caps_actions`, on the one-step
    next observation, drawn from `key` folded with 1) when a CAPS weight is on."""
    actor = _actor(config, actor_params)
    apply = lambda obs: actor.apply(actor_params, obs)
    step_next_obs = batch.next_obs if batch.step_next_obs is None else batch.step_next_obs  # CAPS: one step on
    # the CAPS passes only when a CAPS weight is on (a real branch for one config; a select in a sweep)
    a, penalty = jax.lax.cond((config.caps_temporal > 0) | (config.caps_spatial > 0),
                              lambda: caps_actions(config, apply, batch.obs, step_next_obs, jax.random.fold_in(key, 1)),
                              lambda: (apply(batch.obs), jnp.zeros((), batch.obs.dtype)))
    if config.actor_q == "q1":
        q = q1_apply(config, critic_params, batch.obs, a)
    else:
        q = jnp.minimum(*_critic(config).apply(critic_params, batch.obs, a))
    return -jnp.mean(q) + penalty.astype(q.dtype)


def targets_after_critic_step(config: TD3Config, state: TD3State, critic_params) -> tuple:
    """(target actor, target critic) as `target_update` moves them after every critic step: the target critic
    toward the updated critic (critic-every-step, every-step), the target actor toward the actor as it was before
    this step's actor update (every-step); unchanged otherwise."""
    critic_every_step = config.target_update in ("critic-every-step", "every-step")
    actor_every_step = config.target_update == "every-step"
    target_critic = soft_update(state.target_critic_params, critic_params, config.xi) if critic_every_step \
        else state.target_critic_params
    target_actor = soft_update(state.target_actor_params, state.actor_params, config.xi) if actor_every_step \
        else state.target_actor_params
    return target_actor, target_critic


def targets_after_actor_step(config: TD3Config, state: TD3State, actor_params, critic_params, moved) -> tuple:
    """(target actor, target critic) on an actor step: each target that `targets_after_critic_step` left in place
    (`moved` its result) soft-updated now, the target actor toward the updated actor."""
    target_actor, target_critic = moved
    if config.target_update != "every-step":
        target_actor = soft_update(state.target_actor_params, actor_params, config.xi)
    if config.target_update == "delayed":
        target_critic = soft_update(state.target_critic_params, critic_params, config.xi)
    return target_actor, target_critic


def td3_update(state: TD3State, batch: Transition, key: jax.Array, config: TD3Config,
               progress=0.0) -> tuple[TD3State, dict]:
    """One TD3 step, top to bottom: the critic's target y (`critic_target`), the twin critic's step
    (`critic_step`), the targets `target_update` moves after every critic step (`targets_after_critic_step`), then,
    when (step + 1) % policy_delay == 0 (a `lax.cond`), the actor's step on `actor_loss` against the just-updated
    critic and the targets left for it (`targets_after_actor_step`);
    otherwise actor params, actor optimiser state and the targets not yet moved are returned unchanged bit for bit.

    Both steps are taken at the learning rates times `lr_factor(config, progress)` (`progress`: the fraction of
    the training budget done; the constant schedule ignores it).

    A critic or actor step whose loss or gradient is not finite is skipped (`keep_if`): its parameters and
    optimiser state stay as they were, so one NaN batch cannot poison the networks.

    Metrics (scalars): critic_loss, actor_loss (0.0 on steps without an actor update), q_mean (mean of Q1 and Q2
    on the batch, before the update), target_mean (mean y), skipped (non-finite steps left out: 0, 1 or 2).

    For a population vmapped with a shared step, pass `step` unbatched (in_axes/out_axes None on that field) so
    the predicate stays unbatched and `lax.cond` remains a real branch; a batched step still gives the same
    results, but vmap then turns the cond into a select that runs both branches.
    """
    # static: the constant schedule's program has no multiply at all
    factor = None if config.lr_schedule == "constant" else lr_factor(config, progress)
    y = critic_target(key, config, state, batch)
    critic_params, critic_opt_state, critic_ok, critic_loss, q_mean = critic_step(config, state, batch, y, factor)
    step = state.step + 1
    moved = targets_after_critic_step(config, state, critic_params)

    def actor_and_targets(_):
        loss, grads = jax.value_and_grad(lambda params: actor_loss(config, params, critic_params, batch, key))(
            state.actor_params)
        actor_params, actor_opt_state, ok = guarded_step(loss, grads, state.actor_params, state.actor_opt_state,
                                                         config, factor)
        targets = targets_after_actor_step(config, state, actor_params, critic_params, moved)
        return actor_params, actor_opt_state, *targets, loss.astype(critic_loss.dtype), (~ok).astype(critic_loss.dtype)

    def keep(_):
        zero = jnp.zeros((), critic_loss.dtype)
        return state.actor_params, state.actor_opt_state, *moved, zero, zero

    actor_params, actor_opt_state, target_actor, target_critic, loss, actor_skipped = jax.lax.cond(
        step % config.policy_delay == 0, actor_and_targets, keep, None)
    new_state = TD3State(actor_params=actor_params, critic_params=critic_params, target_actor_params=target_actor,
                         target_critic_params=target_critic, actor_opt_state=actor_opt_state,
                         critic_opt_state=critic_opt_state, step=step)
    metrics = {"critic_loss": critic_loss, "actor_loss": loss, "q_mean": q_mean, "target_mean": jnp.mean(y),
               "skipped": (~critic_ok).astype(critic_loss.dtype) + actor_skipped}
    return new_state, metrics
