"""Environmental disturbances: the paper's d(t), random sinusoids, white-noise force, Gauss-Markov current.

A disturbance is a per-rollout parameter pytree (drawn from a key), a small state advanced once per
control step (noise sample, current velocity), and a pure force function of time evaluated at every
Runge-Kutta stage. Which components are active is static, so inactive ones cost nothing.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from auvjax.config import field
from auvjax.dynamics import column

COMPONENTS = ("paper", "sinusoid", "noise", "current")


def parse_components(spec: str) -> tuple[str, ...]:
    """'paper+current' -> ('paper', 'current'); 'none' -> (). Raises ValueError on unknown names."""
    if spec in ("none", ""):
        return ()
    parts = tuple(spec.split("+"))
    bad = [p for p in parts if p not in COMPONENTS]
    if bad or len(set(parts)) != len(parts):
        raise ValueError(f"'none' or a '+'-joined subset of {', '.join(COMPONENTS)}")
    return parts


@struct.dataclass
class DisturbanceConfig:
    """Which disturbances act and the ranges their per-rollout parameters are drawn from."""

    disturbance: str = field("paper", "'none' or '+'-joined components: paper (d(t) of the paper), sinusoid "
                             "(random per-axis sinusoids), noise (white force, held per step), current "
                             "(Gauss-Markov ocean current through nu_r = nu - nu_current)", static=True)
    paper_gain: float = field(1.0, "scale of the paper's d(t) = [200 sin t, 600 cos t, 10 sin t + 10 cos t]",
                              low=0.0, high=100.0)
    sin_amp: tuple = field((100.0, 300.0, 10.0), "max amplitude of the random sinusoids per axis [N, N, N m]; "
                           "each rollout draws U(0, max)", low=0.0, high=1e5)
    sin_random: bool = field(True, "random sinusoids: amplitude U(0, sin_amp) and phase U(0, 2 pi) per rollout; "
                             "false: exactly sin_amp and sin_phase (frequencies still drawn from the range, so "
                             "sin_freq_low = sin_freq_high fixes them too)", static=True)
    sin_phase: tuple = field((0.0, 0.0, 0.0), "sinusoid phases when --sin-random is false [rad]", low=-100.0,
                             high=100.0)
    sin_freq_low: float = field(0.2, "lowest random-sinusoid frequency [rad/s]", low=0.0, high=100.0)
    sin_freq_high: float = field(1.5, "highest random-sinusoid frequency [rad/s]", low=0.0, high=100.0)
    noise_std: tuple = field((20.0, 60.0, 2.0), "white-noise force std per axis [N, N, N m]", low=0.0, high=1e5)
    current_speed: float = field(0.2, "max mean current speed [m/s]; each rollout draws speed U(0, max) and a "
                                 "uniform direction", low=0.0, high=10.0)
    current_sigma: float = field(0.05, "stationary std of the current's Gauss-Markov part [m/s]", low=0.0, high=10.0)
    current_tau: float = field(30.0, "correlation time of the Gauss-Markov current [s]", low=1e-3, high=1e6)

    @property
    def components(self) -> tuple[str, ...]:
        """The active components."""
        return parse_components(self.disturbance)


@struct.dataclass
class DisturbanceParams:
    """One rollout's disturbance: gains, sinusoid amplitudes/frequencies/phases, noise std, current."""

    paper_gain: jax.Array
    sin_amp: jax.Array
    sin_freq: jax.Array
    sin_phase: jax.Array
    noise_std: jax.Array
    current_mean: jax.Array
    current_sigma: jax.Array
    current_tau: jax.Array


@struct.dataclass
class DisturbanceState:
    """Per-step disturbance state: held noise force (3,) and earth-frame current velocity (2,)."""

    noise: jax.Array
    current: jax.Array


def sample_disturbance(key, cfg: DisturbanceConfig, dtype=jnp.float32) -> tuple[DisturbanceParams, DisturbanceState]:
    """Draw one rollout's disturbance parameters and its initial state."""
    k_amp, k_freq, k_phase, k_speed, k_dir, k_dev = jax.random.split(key, 6)
    u = lambda k, shape: jax.random.uniform(k, shape, dtype)
    if cfg.sin_random:
        sin_amp = jnp.asarray(cfg.sin_amp, dtype) * u(k_amp, (3,))
        sin_phase = 2 * jnp.pi * u(k_phase, (3,))
    else:
        sin_amp, sin_phase = jnp.asarray(cfg.sin_amp, dtype), jnp.asarray(cfg.sin_phase, dtype)
    sin_freq = cfg.sin_freq_low + (cfg.sin_freq_high - cfg.sin_freq_low) * u(k_freq, (3,))
    direction = 2 * jnp.pi * u(k_dir, ())
    speed = cfg.current_speed * u(k_speed, ())
    current_mean = speed * jnp.stack([jnp.cos(direction), jnp.sin(direction)])
    params = DisturbanceParams(
        paper_gain=jnp.asarray(cfg.paper_gain, dtype),
        sin_amp=sin_amp,
        sin_freq=sin_freq,
        sin_phase=sin_phase,
        noise_std=jnp.asarray(cfg.noise_std, dtype),
        current_mean=current_mean,
        current_sigma=jnp.asarray(cfg.current_sigma, dtype),
        current_tau=jnp.asarray(cfg.current_tau, dtype),
    )
    deviation = cfg.current_sigma * jax.random.normal(k_dev, (2,), dtype)
    return params, DisturbanceState(noise=jnp.zeros(3, dtype), current=current_mean + deviation)


def paper_force(t):
    """The paper's d(t) = [200 sin t, 600 cos t, 10 sin t + 10 cos t]."""
    s, c = jnp.sin(t), jnp.cos(t)
    return jnp.stack([200 * s, 600 * c, 10 * s + 10 * c])


def force(t, components, params: DisturbanceParams, state: DisturbanceState):
    """Disturbance force d(t) in the body frame (sum of the active force components)."""
    d = jnp.zeros_like(params.sin_amp)
    if "paper" in components:
        d = d + params.paper_gain * column(paper_force(t), d)
    if "sinusoid" in components:
        d = d + params.sin_amp * jnp.sin(params.sin_freq * t + params.sin_phase)
    if "noise" in components:
        d = d + state.noise
    return d


def current_body(c, s, components, state: DisturbanceState):
    """Current velocity in the body frame nu_current = J(psi)^T [Vx, Vy, 0], or None without a current."""
    if "current" not in components:
        return None
    vx, vy = state.current[0], state.current[1]
    return jnp.stack([c * vx + s * vy, -s * vx + c * vy, jnp.zeros_like(vx)])


def advance(key, components, params: DisturbanceParams, state: DisturbanceState, dt) -> DisturbanceState:
    """Step the disturbance state over dt: fresh held noise, exact Gauss-Markov (Ornstein-Uhlenbeck) current update.

    `key` is one key for one rollout, or a batch of N keys for N rollouts stored batch-last.
    """
    if key.ndim:
        one = lambda k, p, s: advance(k, components, p, s, dt)
        return jax.vmap(one, in_axes=(0, -1, -1), out_axes=-1)(key, params, state)
    k_noise, k_cur = jax.random.split(key)
    noise, current = state.noise, state.current
    if "noise" in components:
        noise = params.noise_std * jax.random.normal(k_noise, (3,), noise.dtype)
    if "current" in components:
        phi = jnp.exp(-dt / params.current_tau)
        kick = params.current_sigma * jnp.sqrt(1 - phi * phi) * jax.random.normal(k_cur, (2,), current.dtype)
        current = params.current_mean + phi * (current - params.current_mean) + kick
    return DisturbanceState(noise=noise, current=current)
