"""Held-out evaluation of L (nominal law) against LRL (nominal law + learned compensator) on the same scenarios."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from auvjax import closed_loop as cl
from auvjax.env import EnvConfig, observe, stacked, window_push, window_start
from auvjax.metrics import AXES
from auvjax.rollout import Stateful, make_rollout
from auvjax.stats import paired, summarize
from auvjax.td3 import TD3Config, policy_apply


def compensator(env_cfg: EnvConfig, td3_cfg: TD3Config, actor_params=None, policy=None):
    """measurement -> tau_extra = scale * actor(observe(measurement)); without `actor_params` the returned function
    takes them as a second argument, `(measurement, actor_params)`, so one compiled rollout serves any parameters.
    `policy(params, obs) -> action in [-1, 1]^3` replaces this project's actor (e.g. a peer library's). With
    `obs_history` > 1 it is a `rollout.Stateful` that carries the environment's window of observations (started and
    pushed as `env.reset` and `env.step` do), so the actor sees what it saw in training."""
    scale = jnp.asarray(env_cfg.action_scale)
    if policy is None:
        policy = lambda params, obs: policy_apply(td3_cfg, params, obs)

    def apply(meas: cl.Measurement, params):
        return scale.astype(meas.nu.dtype) * policy(params, observe(env_cfg, meas))

    if env_cfg.obs_history > 1:
        def apply_window(meas: cl.Measurement, window, params):
            obs = observe(env_cfg, meas)
            window = window_push(window, obs)
            return scale.astype(meas.nu.dtype) * policy(params, stacked(obs, window)), window

        start = lambda meas: window_start(env_cfg, observe(env_cfg, meas))
        return Stateful(start, apply_window if actor_params is None
                        else (lambda meas, window: apply_window(meas, window, actor_params)))
    return apply if actor_params is None else (lambda meas: apply(meas, actor_params))


def learned_rollout(env_cfg: EnvConfig, td3_cfg: TD3Config, sim: cl.SimConfig, num_rollouts: int,
                    actor_params=None, **kwargs):
    """`make_rollout` of LRL: the compensator of (env_cfg, td3_cfg) with its action scale (for the saturation
    fraction); without `actor_params` the run takes them as its argument (and the configs key its program in the
    executable cache)."""
    return make_rollout(sim, num_rollouts, compensator=compensator(env_cfg, td3_cfg, actor_params),
                        action_scale=env_cfg.action_scale,
                        cache_key=(env_cfg, td3_cfg) if actor_params is None else None, **kwargs)


def oracle_sim(sim: cl.SimConfig) -> cl.SimConfig:
    """The same simulation under the oracle law (true model, true disturbance fed forward): the floor."""
    return sim.replace(controller=sim.controller.replace(controller="oracle"))


def eval_sim(env_cfg: EnvConfig, horizon: float) -> cl.SimConfig:
    """The evaluation simulation: the training scenario distribution, from mission time 0, over `horizon`."""
    return env_cfg.sim.replace(horizon=horizon)


def reduction(base: dict, learned: dict) -> dict:
    """Unpaired relative MSE reduction 1 - LRL/L of the means, each over its own non-diverged rollouts, per axis,
    whole horizon and steady state (None where undefined)."""
    out = {}
    for name in ("mse", "mse_steady"):
        out[name] = {a: (1.0 - learned[name][a] / base[name][a]) if base[name][a] and learned[name][a] is not None
                     else None for a in AXES}
    return out


def comparison(base_run: tuple, learned_run: tuple, oracle_run: tuple | None = None) -> dict:
    """{"L", "LRL": summaries over each one's non-diverged rollouts, "reduction": unpaired, "paired": ...} from the
    (per_rollout, diverged) of L and LRL on the same scenarios (and "oracle", its summary, when given).

    `paired` leaves out every scenario that diverged under either: `n`, `excluded`, `reduction_median` (1 - median
    of the per-rollout MSE ratios LRL/L), `reduction_of_means`, `ratio` quartiles, `steady` (the same for the steady
    MSE), and `L`/`LRL` summaries over the kept scenarios.
    """
    base, learned = summarize(*base_run), summarize(*learned_run)
    pair = paired({"L": base_run, "LRL": learned_run}, base="L")
    block = {"n": pair["n"], "excluded": pair["excluded"], **pair["vs_base"]["LRL"], **pair["summaries"]}
    out = {"L": base, "LRL": learned, "reduction": reduction(base, learned), "paired": block}
    if oracle_run is not None:
        out["oracle"] = summarize(*oracle_run)
    return out


@functools.lru_cache(maxsize=16)
def _rollout(sim: cl.SimConfig, num_rollouts: int, learned: tuple | None = None, trajectory: bool = False):
    """`make_rollout` of L (or, with `learned` = (env_cfg, td3_cfg), of LRL taking the actor parameters), kept per
    configuration: evaluating again with the same configs (a resumed run, `evaluate` on several runs, a notebook)
    reuses the traced program instead of tracing it again (and a new process loads it from the executable cache:
    `make_rollout`)."""
    if learned is None:
        return make_rollout(sim, num_rollouts, trajectory=trajectory)
    return learned_rollout(*learned, sim, num_rollouts, trajectory=trajectory)


def compare(env_cfg: EnvConfig, td3_cfg: TD3Config, actor_params, key, num_rollouts: int, horizon: float,
            oracle: bool = False) -> dict:
    """`comparison` of L and LRL (and the oracle, if asked) on `num_rollouts` scenarios drawn from `key` (use a
    validation or test stream key)."""
    sim = eval_sim(env_cfg, horizon)
    base = _rollout(sim, num_rollouts)(key)[:2]
    learned = _rollout(sim, num_rollouts, (env_cfg, td3_cfg))(key, actor_params)[:2]
    floor = jax.device_get(_rollout(oracle_sim(sim), num_rollouts)(key)[:2]) if oracle else None
    return comparison(jax.device_get(base), jax.device_get(learned), floor)


def traces(env_cfg: EnvConfig, td3_cfg: TD3Config, actor_params, key, horizon: float) -> dict:
    """Trajectories of one held-out rollout under L and LRL (for figures)."""
    sim = eval_sim(env_cfg, horizon)
    _, _, base = _rollout(sim, 1, trajectory=True)(key)
    _, _, learned = _rollout(sim, 1, (env_cfg, td3_cfg), trajectory=True)(key, actor_params)
    return {"L": jax.device_get(base), "LRL": jax.device_get(learned)}
