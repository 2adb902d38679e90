"""One sample of the closed loop, shared by rollouts and the RL environment: measure, control, advance, check.

A `Scenario` is everything drawn once per rollout (true plant, disturbance, start time); a `LoopState`
is what evolves. Functions here act on one rollout (3,) or natively on a batch (3, N) with the batch on the last axis.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from auvjax import actuator, navigation, observer, sensors
from auvjax import disturbances as dist
from auvjax.config import field
from auvjax.controller import ControllerConfig, Tracking, backstepping, sliding_term, tracking_error, virtual_control
from auvjax.disturbances import DisturbanceConfig, DisturbanceParams, DisturbanceState
from auvjax.dynamics import AUVParams, column, columns, cos_sin, rotate_T
from auvjax.plant import PlantConfig, PlantState, nominal_params, plant_step, saturate, true_params
from auvjax.references import Path, ReferenceConfig, draw_path, drawn, reference
from auvjax.sensors import SensorConfig

STARTS = ("origin", "on-reference")
DTYPES = ("float32", "float64")


@struct.dataclass
class SimConfig:
    """Everything a closed-loop simulation needs; static fields fix the compiled program's shape."""

    plant: PlantConfig = PlantConfig()
    disturbance: DisturbanceConfig = DisturbanceConfig()
    reference: ReferenceConfig = ReferenceConfig()
    controller: ControllerConfig = ControllerConfig()
    sensors: SensorConfig = SensorConfig()
    nav: navigation.NavigationConfig = navigation.NavigationConfig()
    dt: float = field(0.1, "control sample time T [s]", static=True, low=1e-4, high=10.0)
    substeps: int = field(1, "RK4 physics substeps per sample time", static=True, low=1, high=1000)
    horizon: float = field(100.0, "simulated time [s]", static=True, low=1e-3, high=1e6)
    start: str = field("on-reference", "initial state: on-reference (on the path with its velocity) or origin "
                       "(eta = nu = 0, the paper: asks ~20 m/s surge for the 20 m initial error and diverges under "
                       "model error; README)", static=True, choices=STARTS)
    steady_t0: float = field(30.0, "start of the steady-state window for mse_steady [s]", low=0.0)
    nu_max: float = field(20.0, "divergence bound on |u| and |v| [m/s]", low=0.0)
    r_max: float = field(2.0, "divergence bound on the yaw rate |r| [rad/s] (20x the paper circle's 0.1 rad/s; "
                         "a vehicle turning faster is spinning out of control)", low=0.0)
    err_max: float = field(500.0, "divergence bound on the position error [m]", low=0.0)
    heading_slip_max: float = field(3.141592653589793, "outcome heading_lost when the heading error, unwrapped, "
                                    "exceeds this [rad] (past pi the wrapped law pulls the vehicle on to the next "
                                    "full turn: a full-turn slip)", low=0.0)
    heading_rms_max: float = field(0.3, "outcome heading_lost when the RMS heading error over the steady window "
                                   "exceeds this [rad] (a settled offset or a limit cycle; README)", low=0.0)
    hf_cutoff: float = field(2.0, "control-quality metric: the fraction of tau's power above this frequency [rad/s] "
                             "(twice the paper's 1 rad/s disturbance)", low=1e-6, high=1e6)
    estimate_actuator: bool = field(False, "run the law's thrust-lag model (time constant --lag-hat) beside any law "
                                    "and hand its estimate tau_hat of the delivered thrust to the compensator's "
                                    "observation (extended or relative)", static=True)
    estimate_disturbance: bool = field(False, "run the disturbance observer (bandwidth --dob-bandwidth) beside any "
                                       "law and hand its estimate d_hat of the lumped disturbance (model error + d) "
                                       "to the compensator's observation (extended or relative)", static=True)
    comp_lowpass: float = field(0.0, "time constant of a first-order low-pass on the compensator's output [s] "
                                "(0: none); applied in training and evaluation alike", low=0.0, high=1e3)
    dtype: str = field("float32", "floating-point precision (float64 needs JAX_ENABLE_X64=1)", static=True,
                       choices=DTYPES)

    @property
    def num_steps(self) -> int:
        """Samples in the horizon."""
        return int(round(self.horizon / self.dt))

    @property
    def jdtype(self):
        """The JAX dtype; float64 must have been enabled."""
        if self.dtype == "float64" and not jax.config.jax_enable_x64:
            raise ValueError("dtype float64 needs JAX_ENABLE_X64=1 (or jax.config.update('jax_enable_x64', True))")
        return jnp.dtype(self.dtype)


@struct.dataclass
class Scenario:
    """One rollout's draw: the true plant, its disturbance, the mission time at which it starts (and its path)."""

    plant: AUVParams
    disturbance: DisturbanceParams
    t0: jax.Array
    sensor_bias: jax.Array = None  # (2, 3): the constant bias of the measured eta and nu (None: no sensor noise)
    path: Path = None  # this rollout's own path (None: the configured fixed path, shared by every rollout)


@struct.dataclass
class LoopState:
    """Plant state, integral of the tracking error z, disturbance state, last compensation and divergence flag."""

    plant: PlantState
    z: jax.Array
    dist: DisturbanceState
    tau_extra: jax.Array
    diverged: jax.Array
    observer: jax.Array = None  # the disturbance observer's state z (controller dob or estimate_disturbance only)
    sensor_white: jax.Array = None  # (2, 3): the white sensor noise of the next measurement (sensor noise only)
    actuator: actuator.ActuatorState = None  # the law's thrust-lag model (with --actuator or --estimate-actuator)
    nav: navigation.NavState = None  # the navigation filter's latest posterior (--navigation kalman only)


@struct.dataclass
class Measurement:
    """What the controller sees at one sample: time, pose, velocity, reference, tracking and the nominal tau."""

    t: jax.Array
    eta: jax.Array
    nu: jax.Array
    eta_d: jax.Array
    trk: Tracking
    tau_nominal: jax.Array
    tau_extra_prev: jax.Array
    e_true: jax.Array = None  # the true tracking error (trk.e is the measured one), for the metrics and the reward
    eta_d_dot: jax.Array = None  # the reference's velocity and acceleration (earth frame) and the error integral z
    eta_d_ddot: jax.Array = None
    z: jax.Array = None
    d_hat: jax.Array = None  # the disturbance observer's estimate of the lumped disturbance (when the loop runs one)
    actuator: actuator.ActuatorState = None  # the thrust-lag model with this sample's law output (tau_hat not advanced)
    nav: navigation.NavState = None  # the navigation filter's posterior at this sample (--navigation kalman only)


def draw_scenario(key, cfg: SimConfig, t0=0.0) -> tuple[Scenario, DisturbanceState]:
    """Draw the true plant and disturbance of one rollout (and its path, when the reference is drawn), and the
    disturbance's initial state."""
    k_plant, k_dist = jax.random.split(key)
    dtype = cfg.jdtype
    dparams, dstate = dist.sample_disturbance(k_dist, cfg.disturbance, dtype)
    bias = sensors.draw_bias(key, cfg.sensors, dtype) if cfg.sensors.sensor_noise else None
    path = draw_path(jax.random.fold_in(key, 2), cfg.reference, dtype) if drawn(cfg.reference) else None
    return Scenario(true_params(k_plant, cfg.plant, dtype), dparams, jnp.asarray(t0, dtype), bias, path), dstate


def runs_observer(cfg: SimConfig) -> bool:
    """Whether the loop carries the disturbance observer: for the dob law, or for the observation."""
    return cfg.controller.controller == "dob" or cfg.estimate_disturbance


def runs_actuator(cfg: SimConfig) -> bool:
    """Whether the loop carries the law's thrust-lag model: for an inverting law, or for the observation."""
    return cfg.controller.actuator != "none" or cfg.estimate_actuator


def observer_model(cfg: SimConfig, like) -> tuple[AUVParams, jax.Array]:
    """The disturbance observer's model (the nominal one) and its gain g = 1 - exp(-l T), shaped like `like`."""
    return (columns(nominal_params(cfg.plant, like.dtype), like),
            observer.observer_gain(cfg.controller.dob_bandwidth, cfg.dt, like))


def initial_state(cfg: SimConfig, scen: Scenario, dstate: DisturbanceState, offset=None) -> LoopState:
    """Start at the origin at rest (the paper) or on the reference with its velocity, plus an optional eta offset."""
    dtype = cfg.jdtype
    zeros = jnp.zeros(3, dtype)
    if cfg.start == "origin":
        eta, nu = zeros, zeros
    else:
        eta, eta_d_dot, _ = reference(scen.t0, cfg.reference, scen.path)
        nu = rotate_T(*cos_sin(eta[2]), eta_d_dot)
    if offset is not None:
        eta = eta + offset
    white = jnp.zeros((2, 3), dtype) if cfg.sensors.sensor_noise else None
    eta_m, nu_m = (eta, nu) if white is None else sensors.measured(eta, nu, scen.sensor_bias, white)
    nav = None
    if cfg.nav.navigation == "kalman":  # the filter starts at the first measurement, which it then sees as is
        nav = navigation.initial(eta_m, nu_m, cfg.sensors)
        eta_m, nu_m = navigation.estimate(nav)
    z_obs = None
    if runs_observer(cfg):  # start with a zero estimate at the first measurement
        model, gain = observer_model(cfg, nu_m)
        z_obs = observer.initial(model, nu_m, gain, cfg.dt)
    act = actuator.initial(zeros) if runs_actuator(cfg) else None
    return LoopState(PlantState(eta, nu, zeros), zeros, dstate, zeros, jnp.asarray(False), z_obs, white, act, nav)


def measure(cfg: SimConfig, scen: Scenario, state: LoopState, t) -> Measurement:
    """Reference, tracking error, virtual control and the chosen law's tau at time t (mission time t0 + t), from the
    measured eta and nu (the true ones without sensor noise; the navigation filter's estimate with --navigation
    kalman); `e_true` is the true tracking error."""
    time = scen.t0 + t
    eta, nu = state.plant.eta, state.plant.nu
    if cfg.sensors.sensor_noise:
        eta, nu = sensors.measured(eta, nu, scen.sensor_bias, state.sensor_white)
    nav = state.nav
    if cfg.nav.navigation == "kalman":  # the law sees the filter's estimate (at t = 0 its first, from initial_state)
        stepped = navigation.step(state.nav, eta, nu, cfg.dt, cfg.sensors, cfg.nav)
        nav = jax.tree.map(lambda first, later: jnp.where(t > 0, later, first), state.nav, stepped)
        eta, nu = navigation.estimate(nav)
    ref = tuple(column(r, eta) for r in reference(time, cfg.reference, scen.path))
    trk = virtual_control(eta, nu, state.z, ref, cfg.controller)
    kind = cfg.controller.controller
    d_hat = None
    if runs_observer(cfg):
        model, gain = observer_model(cfg, nu)
        d_hat = observer.estimate(model, state.observer, nu, gain, cfg.dt)
    if kind in ("nominal", "dob", "smc"):
        tau = backstepping(columns(nominal_params(cfg.plant, eta.dtype), nu), nu, trk, cfg.controller)
        if kind == "dob":
            tau = tau - d_hat
        elif kind == "smc":
            tau = tau + sliding_term(nu, trk, cfg.controller)
    elif kind == "oracle":
        comps = cfg.disturbance.components
        c, s = cos_sin(eta[2])
        nu_cur = dist.current_body(c, s, comps, state.dist)
        nu_r = nu if nu_cur is None else nu - nu_cur
        d_mid = dist.force(time + 0.5 * cfg.dt, comps, scen.disturbance, state.dist)
        tau = backstepping(scen.plant, nu, trk, cfg.controller, nu_r=nu_r) - d_mid
    else:
        tau = jnp.zeros_like(nu)
    act = state.actuator
    if cfg.controller.actuator != "none":
        ctl = cfg.controller
        tau, act = actuator.lead(act, tau, ctl.lag_hat, ctl.lead_filter, cfg.dt)
    estimated = cfg.sensors.sensor_noise or cfg.nav.navigation != "none"
    e_true = tracking_error(state.plant.eta, ref[0]) if estimated else trk.e
    eta_d, eta_d_dot, eta_d_ddot = (jnp.broadcast_to(r, eta.shape) for r in ref)
    return Measurement(time, eta, nu, eta_d, trk, tau, state.tau_extra, e_true, eta_d_dot=eta_d_dot,
                       eta_d_ddot=eta_d_ddot, z=state.z, d_hat=d_hat, actuator=act, nav=nav)


def is_bad(cfg: SimConfig, plant: PlantState, e) -> jax.Array:
    """Divergence test: a non-finite state, |u| or |v| beyond nu_max, |r| beyond r_max, or a position error beyond
    err_max."""
    finite = jnp.all(jnp.isfinite(plant.eta), axis=0) & jnp.all(jnp.isfinite(plant.nu), axis=0)
    too_fast = (jnp.abs(plant.nu[0]) > cfg.nu_max) | (jnp.abs(plant.nu[1]) > cfg.nu_max) \
        | (jnp.abs(plant.nu[2]) > cfg.r_max)
    too_far = jnp.hypot(e[0], e[1]) > cfg.err_max
    return ~finite | too_fast | too_far


def advance(cfg: SimConfig, scen: Scenario, state: LoopState, meas: Measurement, tau_extra, key) -> LoopState:
    """Apply tau_nominal + tau_extra over one sample (the observer sees the saturated command, the next measurement
    fresh white noise); a rollout that goes bad is flagged and frozen from then on."""
    comps = cfg.disturbance.components
    tau_cmd = meas.tau_nominal + tau_extra
    plant = plant_step(cfg.plant, comps, scen.plant, scen.disturbance, state.dist, state.plant, tau_cmd, meas.t,
                       cfg.dt, cfg.substeps)
    z_obs, white, act = state.observer, state.sensor_white, state.actuator
    u = saturate(tau_cmd, column(cfg.plant.tau_max, tau_cmd))
    tau_seen = u  # what the observer takes as delivered over the sample
    if runs_actuator(cfg):
        act, tau_mean = actuator.advance(meas.actuator, u, cfg.controller.lag_hat, cfg.dt)
        if cfg.controller.actuator != "none":
            tau_seen = tau_mean
    if runs_observer(cfg):
        model, gain = observer_model(cfg, meas.nu)
        z_obs = observer.update(model, z_obs, meas.nu, tau_seen, gain, cfg.dt)
    if cfg.sensors.sensor_noise:
        white = sensors.draw_white(key, cfg.sensors, white)
    nxt = LoopState(plant, state.z + cfg.dt * meas.trk.e, dist.advance(key, comps, scen.disturbance, state.dist, cfg.dt),
                    tau_extra, state.diverged, z_obs, white, act, meas.nav)
    bad = state.diverged | is_bad(cfg, plant, meas.e_true)
    frozen = jax.tree.map(lambda new, old: jnp.where(bad, old, new), nxt, state)
    return frozen.replace(diverged=bad)


def compensation(cfg: SimConfig, state: LoopState, tau_extra):
    """The compensation the thrusters receive: `tau_extra` through the first-order low-pass of time constant
    comp_lowpass (exact for a held input: alpha = 1 - exp(-T / tc)); without a low-pass, `tau_extra` itself."""
    tc = jnp.asarray(cfg.comp_lowpass, tau_extra.dtype)
    alpha = -jnp.expm1(-cfg.dt / jnp.where(tc > 0, tc, 1.0))
    return jnp.where(tc > 0, state.tau_extra + alpha * (tau_extra - state.tau_extra), tau_extra)  # exact when off


def applied_tau(cfg: SimConfig, meas: Measurement, tau_extra):
    """The thrust command after saturation, and whether each axis saturated."""
    tau_max = column(cfg.plant.tau_max, meas.nu)
    tau = meas.tau_nominal + tau_extra
    return saturate(tau, tau_max), jnp.abs(tau) > tau_max
