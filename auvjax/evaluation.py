"""Held-out evaluation of L (nominal law) against LRL (nominal law + learned compensator)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from auvjax import closed_loop as cl
from auvjax.env import EnvConfig, observe
from auvjax.metrics import AXES
from auvjax.rollout import evaluate, make_rollout
from auvjax.td3 import TD3Config, policy_apply

EVAL_STREAM = 0x5EED_E7A1  # folded into the seed: evaluation draws never coincide with training draws


def compensator(env_cfg: EnvConfig, td3_cfg: TD3Config, actor_params=None):
    """measurement -> tau_extra = scale * actor(observe(measurement)); without `actor_params` the returned function
    takes them as a second argument, `(measurement, actor_params)`, so one compiled rollout serves any parameters."""
    scale = jnp.asarray(env_cfg.action_scale)

    def apply(meas: cl.Measurement, params):
        return scale.astype(meas.nu.dtype) * policy_apply(td3_cfg, params, observe(env_cfg, meas))

    return apply if actor_params is None else (lambda meas: apply(meas, actor_params))


def eval_sim(env_cfg: EnvConfig, horizon: float) -> cl.SimConfig:
    """The evaluation simulation: the training scenario distribution, from mission time 0, over `horizon`."""
    return env_cfg.sim.replace(horizon=horizon)


def eval_key(seed: int):
    """The held-out evaluation key of a seed."""
    return jax.random.fold_in(jax.random.key(seed), EVAL_STREAM)


def reduction(base: dict, learned: dict) -> dict:
    """Relative MSE reduction 1 - LRL/L per axis, whole horizon and steady state (None where undefined)."""
    out = {}
    for name in ("mse", "mse_steady"):
        out[name] = {a: (1.0 - learned[name][a] / base[name][a]) if base[name][a] and learned[name][a] is not None
                     else None for a in AXES}
    return out


def compare(env_cfg: EnvConfig, td3_cfg: TD3Config, actor_params, key, num_rollouts: int, horizon: float) -> dict:
    """{"L": metrics, "LRL": metrics, "reduction": {...}} on the same held-out scenarios for both."""
    sim = eval_sim(env_cfg, horizon)
    base = evaluate(sim, key, num_rollouts)
    learned = evaluate(sim, key, num_rollouts, compensator(env_cfg, td3_cfg), actor_params)
    return {"L": base, "LRL": learned, "reduction": reduction(base, learned)}


def traces(env_cfg: EnvConfig, td3_cfg: TD3Config, actor_params, key, horizon: float) -> dict:
    """Trajectories of one held-out rollout under L and LRL (for figures)."""
    sim = eval_sim(env_cfg, horizon)
    out = {}
    for label, comp, args in (("L", None, ()), ("LRL", compensator(env_cfg, td3_cfg), (actor_params,))):
        _, _, tr = make_rollout(sim, 1, trajectory=True, compensator=comp)(key, *args)
        out[label] = jax.device_get(tr)
    return out
