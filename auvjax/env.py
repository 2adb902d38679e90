"""The compensator's environment, gymnax-style and functional: `reset(key, cfg)` and `step(key, state, a, cfg)`.

The action a in [-1, 1]^3 adds `delta_tau = a * action_scale` to the nominal backstepping tau (through the optional
low-pass `closed_loop.compensation`, as in evaluation). With `obs_history` k > 1 the observation is the last k
samples' observations stacked, newest first, the window kept in the state. Episodes are
time-limited: `step` reports `truncated` at the limit and never auto-resets, so the trainer stores the true
final observation and bootstraps through it. A rollout that diverges is `terminated` once, with a penalty,
then stays frozen (its later transitions are invalid) until the next reset.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from auvjax import closed_loop as cl
from auvjax.config import field
from auvjax.dynamics import cos_sin, rotate_T

OBSERVATIONS = ("paper", "extended", "relative")


@struct.dataclass
class EnvConfig:
    """The simulation an episode runs, the action scale, the observation and the reward."""

    sim: cl.SimConfig = cl.SimConfig(start="on-reference", horizon=20.0)
    action_scale: tuple = field((300.0, 800.0, 40.0), "force of a = +-1 per axis [N, N, N m]: the paper's d(t) "
                                "amplitude (200, 600, 14) plus a margin; in sway the model error adds up to ~500 N on "
                                "the paper's circle, so there the task needs more than 0.99 x 800 N on ~13 percent of "
                                "the samples (experiments/control_rate_split.py, README)", low=0.0, high=1e6)
    observation: str = field("paper", "paper: {x_d, y_d, psi_d, x, y, psi, u, v, r} (angles as sin/cos); extended: "
                             "adds wrapped errors, nu - nu_c, the nominal tau and the previous action; relative: no "
                             "absolute position, heading or time: the errors and their integral in the body frame, "
                             "nu, nu - nu_c, the reference's velocity and acceleration in the body frame, the nominal "
                             "tau and the previous action", static=True, choices=OBSERVATIONS)
    prev_action_obs: bool = field(True, "extended and relative observations end with the previous action; false "
                                  "drops it (the compensator then keeps no memory of its own output, where "
                                  "control_rate_split.py finds the closed loop's least damped fast mode; README)",
                                  static=True)
    obs_force_scale: tuple = field((0.0, 0.0, 0.0), "observation scale of forces (the nominal tau, d_hat, tau_hat) "
                                   "per axis [N, N, N m]; 0: the action scale (--action-scale)", low=0.0, high=1e6)
    scale_from_base: float = field(0.0, "size the action scale to the base law: this multiple of the 99th percentile "
                                   "of the base's error force |M_hat (ds/dt + kv s)| per axis on the seed's "
                                   "validation stream, resolved before training (auvjax/residual.py); the "
                                   "observation keeps the former scale for forces; 0: --action-scale as given",
                                   static=True, low=0.0, high=1e3)
    reward_from_base: bool = field(False, "normalise the reward's error weights to the base law: Q_i = q_weight_i / "
                                   "the base's median MSE_i on the seed's validation stream, resolved before "
                                   "training (auvjax/residual.py)", static=True)
    rate_from_base: bool = field(False, "size rate_weight to the base law: the weight at which a compensation "
                                 "changing as fast as the base's own command (RMS change per sample of its tau) "
                                 "costs as much per step as the reward's error term at the base's median MSE, on "
                                 "the seed's validation stream, resolved before training (auvjax/residual.py)",
                                 static=True)
    q_weight: tuple = field((1.0, 1.0, 1.0), "Q: reward weight on the squared errors (x, y, psi)", low=0.0)
    r_weight: tuple = field((0.01, 0.01, 0.01), "R: reward weight on the squared normalised action", low=0.0)
    rate_weight: float = field(0.0, "reward weight on the squared change of the applied compensation per step, "
                               "in action units (sum over axes of ((tau_extra_k - tau_extra_{k-1}) / scale)^2)",
                               low=0.0, high=1e6)
    nominal_rate_weight: float = field(0.0, "reward weight on the squared change per step of the nominal law's tau "
                                       "that the step causes, in action units (sum over axes of ((tau_nominal_{k+1} "
                                       "- tau_nominal_k) / scale)^2): with rate_weight, the rate of the whole "
                                       "command (the nominal law reacts to the jitter a compensator causes)",
                                       low=0.0, high=1e6)
    nominal_rate_axes: tuple = field((1.0, 1.0, 1.0), "per-axis weights (x, y, psi) inside the nominal-rate penalty: "
                                     "0, 0, 1 penalises only the nominal law's heading moment (its Munk reaction to "
                                     "surge jitter)", low=0.0, high=1e6)
    random_phase: bool = field(True, "start each episode at a random point of the reference (mission time "
                               "t0 ~ U(0, 2 pi / omega))", static=True)
    offset_std: tuple = field((0.5, 0.5, 0.1), "std of the random start offset of eta [m, m, rad]", low=0.0)
    diverge_penalty: float = field(100.0, "extra cost of the step on which a rollout diverges", low=0.0)
    pos_scale: float = field(20.0, "observation scale of positions [m]", low=1e-6)
    vel_scale: float = field(2.0, "observation scale of velocities [m/s, m/s, rad/s x 10]", low=1e-6)
    err_scale: float = field(1.0, "observation scale of position errors [m] (psi: err_scale / 5 rad)", low=1e-6)
    int_scale: float = field(10.0, "relative observation: scale of the error integral, err_scale x int_scale [m s]",
                             low=1e-6)
    acc_scale: float = field(0.5, "relative observation: scale of the reference's acceleration [m/s^2, m/s^2, "
                             "rad/s^2 x 10]", low=1e-6)
    obs_history: int = field(1, "samples of observation history the actor and critics see: the last k observations "
                             "stacked, newest first (kept in the environment state, started by repeating the first "
                             "one; the evaluation rollout carries the same window); 1: the current one only",
                             static=True, low=1, high=16)

    @property
    def episode_steps(self) -> int:
        """Steps in one episode."""
        return self.sim.num_steps


@struct.dataclass
class EnvState:
    """One environment: its scenario, loop state, current measurement, step counter and, with obs_history k > 1,
    the window of its last k observations (k, one sample's length), newest first (else None)."""

    scen: cl.Scenario
    loop: cl.LoopState
    meas: cl.Measurement
    k: jax.Array
    window: jax.Array | None = None


def obs_dim(cfg: EnvConfig) -> int:
    """Length of the observation vector: obs_history times one sample's (`sample_dim`)."""
    return cfg.obs_history * sample_dim(cfg)


def sample_dim(cfg: EnvConfig) -> int:
    """Length of one sample's observation (3 more with the disturbance estimate, 3 more with the thrust
    estimate)."""
    prev = 3 if drops_previous_action(cfg) else 0
    extra = 3 * (with_estimate(cfg) + with_actuator(cfg))
    return {"paper": 11, "extended": 23, "relative": 24}[cfg.observation] - prev + extra


def window_start(cfg: EnvConfig, obs: jax.Array) -> jax.Array | None:
    """The history window at an episode's first sample: its observation repeated obs_history times (None at 1)."""
    return None if cfg.obs_history == 1 else jnp.broadcast_to(obs, (cfg.obs_history,) + obs.shape)


def window_push(window: jax.Array | None, obs: jax.Array) -> jax.Array | None:
    """The window one sample on: `obs` first, the oldest sample dropped (None stays None)."""
    return None if window is None else jnp.concatenate([obs[None], window[:-1]])


def stacked(obs: jax.Array, window: jax.Array | None) -> jax.Array:
    """What the actor sees: the window flattened, newest sample first, or `obs` alone without one."""
    return obs if window is None else window.reshape(-1)


def drops_previous_action(cfg: EnvConfig) -> bool:
    """Whether an observation that would carry the previous action (extended, relative) is told not to."""
    return cfg.observation != "paper" and not cfg.prev_action_obs


def with_estimate(cfg: EnvConfig) -> bool:
    """Whether the observation ends with the disturbance observer's estimate d_hat (never the paper's state)."""
    return cfg.sim.estimate_disturbance and cfg.observation != "paper"


def with_actuator(cfg: EnvConfig) -> bool:
    """Whether the observation ends with the law's estimate tau_hat of the delivered thrust (never the paper's
    state)."""
    return cfg.sim.estimate_actuator and cfg.observation != "paper"


def force_scale(cfg: EnvConfig, dtype) -> jax.Array:
    """The observation's scale of forces per axis: obs_force_scale, or the action scale where that is 0."""
    own, action = jnp.asarray(cfg.obs_force_scale, dtype), jnp.asarray(cfg.action_scale, dtype)
    return jnp.where(own > 0, own, action)


def observe(cfg: EnvConfig, meas: cl.Measurement) -> jax.Array:
    """Normalised observation; angles enter as sin/cos, never as the raw growing psi_d. `relative` is the same for
    any translation and rotation of the whole mission (every vector in the body frame). With
    `sim.estimate_disturbance`, extended and relative end with d_hat, then with `sim.estimate_actuator` with
    tau_hat (body-frame forces over `force_scale`)."""
    parts = [_observe(cfg, meas)]
    if with_estimate(cfg):
        parts.append(meas.d_hat / force_scale(cfg, meas.nu.dtype))
    if with_actuator(cfg):
        parts.append(meas.actuator.tau_hat / force_scale(cfg, meas.nu.dtype))
    return jnp.concatenate(parts) if len(parts) > 1 else parts[0]


def _observe(cfg: EnvConfig, meas: cl.Measurement) -> jax.Array:
    """The observation without the disturbance estimate."""
    vel = jnp.asarray([cfg.vel_scale, cfg.vel_scale, cfg.vel_scale / 10], meas.nu.dtype)
    err = jnp.asarray([cfg.err_scale, cfg.err_scale, cfg.err_scale / 5], meas.nu.dtype)
    scale = force_scale(cfg, meas.nu.dtype)
    if cfg.observation == "relative":
        acc = jnp.asarray([cfg.acc_scale, cfg.acc_scale, cfg.acc_scale / 10], meas.nu.dtype)
        c, s = cos_sin(meas.eta[2])
        body = lambda v: rotate_T(c, s, v)
        return jnp.concatenate([body(meas.trk.e) / err, body(meas.z) / (cfg.int_scale * err), meas.nu / vel,
                                (meas.nu - meas.trk.nu_c) / vel, body(meas.eta_d_dot) / vel,
                                body(meas.eta_d_ddot) / acc, meas.tau_nominal / scale, *prev_action(cfg, meas)])
    angle = lambda a: jnp.stack(cos_sin(a)[::-1])
    parts = [meas.eta_d[:2] / cfg.pos_scale, angle(meas.eta_d[2]), meas.eta[:2] / cfg.pos_scale, angle(meas.eta[2]),
             meas.nu / vel]
    if cfg.observation == "extended":
        parts += [meas.trk.e / err, (meas.nu - meas.trk.nu_c) / vel, meas.tau_nominal / scale,
                  *prev_action(cfg, meas)]
    return jnp.concatenate(parts)


def prev_action(cfg: EnvConfig, meas: cl.Measurement) -> list:
    """The observation's previous-action part: [tau_extra_prev / scale], or nothing with prev_action_obs off."""
    return [meas.tau_extra_prev / jnp.asarray(cfg.action_scale, meas.nu.dtype)] if cfg.prev_action_obs else []


def reset(key, cfg: EnvConfig):
    """Draw a scenario (true plant, disturbance, start phase and offset) and return (obs, state)."""
    sim = cfg.sim
    k_scen, k_phase, k_off = jax.random.split(key, 3)
    dtype = sim.jdtype
    t0 = jnp.zeros((), dtype)
    if cfg.random_phase:
        t0 = jax.random.uniform(k_phase, (), dtype) * 2 * jnp.pi / sim.reference.omega
    scen, dstate = cl.draw_scenario(k_scen, sim, t0)
    offset = jnp.asarray(cfg.offset_std, dtype) * jax.random.normal(k_off, (3,), dtype)
    loop = cl.initial_state(sim, scen, dstate, offset)
    meas = cl.measure(sim, scen, loop, jnp.zeros((), dtype))
    obs = observe(cfg, meas)
    window = window_start(cfg, obs)
    return stacked(obs, window), EnvState(scen, loop, meas, jnp.zeros((), jnp.int32), window)


def step(key, state: EnvState, action, cfg: EnvConfig):
    """Apply tau_nominal + a * scale (low-passed if configured) for one sample; returns (obs, state, reward,
    terminated, truncated, info). The cost is e'Qe + a'Ra + rate_weight * |change of the applied compensation|^2
    + nominal_rate_weight * |change of the nominal tau from this sample to the next|^2 (both in action units; the
    second weighted per axis by nominal_rate_axes).

    `info["valid"]` is False for transitions of a rollout that had already diverged (never store those);
    `info["sq_err"]` is the squared tracking error after the step, per axis; the per-step cost is capped at
    `diverge_penalty` so one wild transition cannot dominate the critic's targets.
    """
    sim = cfg.sim
    dtype = action.dtype
    scale = jnp.asarray(cfg.action_scale, dtype)
    tau_extra = cl.compensation(sim, state.loop, action * scale)
    was_diverged = state.loop.diverged
    loop = cl.advance(sim, state.scen, state.loop, state.meas, tau_extra, key)
    k = state.k + 1
    meas = cl.measure(sim, state.scen, loop, k.astype(dtype) * sim.dt)
    e = meas.e_true  # the true error: with sensor noise the agent observes only the measured one
    terminated = loop.diverged & ~was_diverged
    unit = jnp.where(scale > 0, scale, 1.0)
    rate = (tau_extra - state.loop.tau_extra) / unit
    nominal_rate = (meas.tau_nominal - state.meas.tau_nominal) / unit
    cost = jnp.sum(jnp.asarray(cfg.q_weight, dtype) * e * e) + jnp.sum(jnp.asarray(cfg.r_weight, dtype) * action**2) \
        + cfg.rate_weight * jnp.sum(rate * rate) \
        + cfg.nominal_rate_weight * jnp.sum(jnp.asarray(cfg.nominal_rate_axes, dtype) * nominal_rate * nominal_rate)
    cost = jnp.minimum(cost, cfg.diverge_penalty) + jnp.where(terminated, cfg.diverge_penalty, 0.0)
    truncated = k >= cfg.episode_steps
    obs = observe(cfg, meas)
    window = window_push(state.window, obs)
    info = {"valid": ~was_diverged, "sq_err": e * e, "diverged": terminated}
    return stacked(obs, window), EnvState(state.scen, loop, meas, k, window), -cost, terminated, truncated, info

