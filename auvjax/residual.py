"""Residual learning sized to its base law: the action scale and the reward's weights read off the base's own
closed loop on the seed's validation stream, before training.

Every law here shares the ideal closed loop s_dot = -kv s of the velocity error s = nu - nu_c (`controller.py`):
with the true model and disturbance fed forward it holds exactly. The base's error force

    f_k = M_hat ((s_{k+1} - s_k) / T + kv s_k),

from the true state, is the force by which the vehicle leaves that ideal loop at sample k: what a residual on this
base would have to add. `--scale-from-base c` sets the action scale to c times its 99th percentile per axis (over
every sample of the non-diverged validation rollouts); the observation keeps the former scale for forces, so the
network's inputs do not change with it. `--reward-from-base` divides the reward's error weights by the base's median
MSE per axis over the same rollouts, so the critic still sees a signal of order one when the base is already good.
`--rate-from-base` sets the reward's rate weight (`rate_weight`, on the compensation's change per sample in action
units) to the weight at which a compensation changing as fast as the base's own command costs as much per step as
the reward's error term at the base's median MSE:

    rate_weight = sum_i Q_i MSE_i / sum_i (d_i / s_i)^2,

with Q the reward's (sized) error weights, MSE the base's median MSE, d_i the RMS change per sample of the base's
applied tau over the same samples and s_i the (sized) action scale. All are resolved on the host by
`size_to_base`, which returns a plain config (the switches off, the sized values in place) and the record of what
it measured.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import closed_loop as cl
from auvjax import programs
from auvjax.controller import virtual_control
from auvjax.dynamics import column, columns
from auvjax.metrics import AXES
from auvjax.plant import nominal_params
from auvjax.references import reference
from auvjax.rollout import draw_batch, is_stochastic
from auvjax.streams import stream_key

PERCENTILE = 99.0


def error_force_run(sim: cl.SimConfig, num_rollouts: int):
    """A jitted `run(key) -> (|f| (steps, 3, N), squared true error (steps, 3, N), applied tau (steps, 3, N),
    diverged (N,))` of the base law alone on N rollouts (f: the error force of the module docstring)."""
    dt = sim.dt

    def true_s(scen, state, t):
        ref = tuple(column(r, state.plant.nu) for r in reference(scen.t0 + t, sim.reference, scen.path))
        return state.plant.nu - virtual_control(state.plant.eta, state.plant.nu, state.z, ref, sim.controller).nu_c

    def run(key):
        scen, state, step_keys = draw_batch(key, sim, num_rollouts)
        mass = columns(nominal_params(sim.plant, sim.jdtype), state.plant.nu).mass
        kv = column(sim.controller.kv, state.plant.nu)

        def body(state, k):
            t = k.astype(sim.jdtype) * dt
            keys = jax.vmap(jax.random.fold_in, (0, None))(step_keys, k) if is_stochastic(sim) else step_keys
            meas = cl.measure(sim, scen, state, t)
            nxt = cl.advance(sim, scen, state, meas, jnp.zeros_like(meas.nu), keys)
            s, s_next = true_s(scen, state, t), true_s(scen, nxt, t + dt)
            force = mass * ((s_next - s) / dt + kv * s)
            return nxt, (jnp.abs(force), meas.e_true ** 2, cl.applied_tau(sim, meas, jnp.zeros_like(meas.nu))[0])

        state, (force, sq, tau) = jax.lax.scan(body, state, jnp.arange(sim.num_steps))
        return force, sq, tau, state.diverged

    return programs.cached_jit(run, closure=(sim, num_rollouts))


def base_levels(sim: cl.SimConfig, key, num_rollouts: int) -> dict:
    """The base's 99th-percentile error force, median MSE and RMS change per sample of its applied tau, per axis,
    over its non-diverged rollouts of `key`."""
    force, sq, tau, diverged = (np.asarray(x, np.float64)
                                for x in jax.device_get(error_force_run(sim, num_rollouts)(key)))
    kept = ~diverged.astype(bool)
    if not kept.any():
        raise ValueError("the base law diverged on every validation rollout: nothing to size the residual to")
    f = force[:, :, kept].transpose(1, 0, 2).reshape(3, -1)
    mse = sq[:, :, kept].mean(axis=0)
    change = np.diff(tau[:, :, kept], axis=0)
    rate_rms = np.sqrt((change ** 2).mean(axis=(0, 2)))
    return {"force_p99": {a: float(np.percentile(f[i], PERCENTILE)) for i, a in enumerate(AXES)},
            "mse_median": {a: float(np.median(mse[i])) for i, a in enumerate(AXES)},
            "tau_change_rms": {a: float(rate_rms[i]) for i, a in enumerate(AXES)},
            "rollouts": int(num_rollouts), "diverged": int((~kept).sum())}


def sizes_to_base(cfg) -> bool:
    """Whether a training config asks for its action scale, reward or rate weight to be sized to its base law."""
    return cfg.env.scale_from_base > 0 or cfg.env.reward_from_base or cfg.env.rate_from_base


def size_to_base(cfg, seed: int, num_rollouts: int = 256):
    """(config, record): `cfg` (a TrainConfig) with its action scale, reward weights and rate weight sized to the
    base law on the seed's validation stream (evaluation horizon, from mission time 0) as its switches ask, the
    switches off."""
    env = cfg.env
    if not sizes_to_base(cfg):
        return cfg, None
    levels = base_levels(env.sim.replace(horizon=cfg.eval_horizon), stream_key(seed, "validation"), num_rollouts)
    record = {"stream": f"stream_key({seed}, 'validation')", **levels}
    new = {"scale_from_base": 0.0, "reward_from_base": False, "rate_from_base": False}
    if env.scale_from_base > 0:
        scale = tuple(env.scale_from_base * levels["force_p99"][a] for a in AXES)
        if not all(np.isfinite(scale)) or min(scale) <= 0:
            raise ValueError(f"the base's error force gives no action scale: {scale}")
        new["action_scale"] = scale
        new["obs_force_scale"] = tuple(o if o > 0 else s for o, s in zip(env.obs_force_scale, env.action_scale))
        record["action_scale"] = list(scale)
    if env.reward_from_base:
        weights = tuple(q / max(levels["mse_median"][a], 1e-12) for q, a in zip(env.q_weight, AXES))
        new["q_weight"] = weights
        record["q_weight"] = list(weights)
    if env.rate_from_base:
        q, scale = new.get("q_weight", env.q_weight), new.get("action_scale", env.action_scale)
        error = sum(w * levels["mse_median"][a] for w, a in zip(q, AXES))
        rate = sum((levels["tau_change_rms"][a] / s) ** 2 for s, a in zip(scale, AXES))
        if not rate > 0 or not np.isfinite(error / rate):
            raise ValueError(f"the base's command does not change: no rate weight to size ({rate})")
        new["rate_weight"] = float(error / rate)
        record["rate_weight"] = new["rate_weight"]
    return cfg.replace(env=env.replace(**new)), record
