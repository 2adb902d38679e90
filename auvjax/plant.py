"""The true plant: nominal model times (1 + delta) (eq. 4), thrust limits and lag, one held-input sample step."""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from auvjax import disturbances as dist
from auvjax.config import field
from auvjax.dynamics import (PAPER_DAMP_LIN, PAPER_DAMP_QUAD, PAPER_MASS, AUVParams, column, cos_sin, integrate,
                             make_params, nu_dot, rotate)

ERROR_MODES = ("uniform", "plus", "minus")


@struct.dataclass
class PlantConfig:
    """Nominal model, the size of the model error, and actuator limits."""

    mass: tuple = field(PAPER_MASS, "nominal inertia (Mx, My, Mpsi) [kg, kg, kg m^2]", low=1e-3, high=1e7)
    damp_lin: tuple = field(PAPER_DAMP_LIN, "nominal linear damping (Xu, Yv, Nr)", low=0.0, high=1e7)
    damp_quad: tuple = field(PAPER_DAMP_QUAD, "nominal quadratic damping (Du, Dv, Dr)", low=0.0, high=1e7)
    eps_mass: float = field(0.1, "relative model error of the masses: true = nominal (1 + delta), "
                            "delta ~ U(-eps, eps)", low=0.0, high=0.9)
    eps_damp: float = field(0.25, "relative model error of the linear and quadratic damping", low=0.0, high=0.9)
    error_mode: str = field("uniform", "how delta is drawn: uniform per coefficient and rollout, or the signed "
                            "corners plus (all +eps) / minus (all -eps)", static=True, choices=ERROR_MODES)
    tau_max: tuple = field((float("inf"),) * 3, "thrust saturation |tau_i| <= tau_max_i [N, N, N m] (inf: none)",
                           low=0.0)
    thrust_lag: float = field(0.0, "first-order thrust lag time constant [s] (0: none)", static=True, low=0.0, high=100.0)


@struct.dataclass
class PlantState:
    """Pose eta (earth frame), velocity nu (body frame), delivered thrust tau (used with a thrust lag)."""

    eta: jax.Array
    nu: jax.Array
    tau: jax.Array


def nominal_params(cfg: PlantConfig, dtype=jnp.float32) -> AUVParams:
    """The controller's model (hat M, hat D)."""
    return make_params(cfg.mass, cfg.damp_lin, cfg.damp_quad, dtype)


def true_params(key, cfg: PlantConfig, dtype=jnp.float32) -> AUVParams:
    """One rollout's true plant: each coefficient times (1 + delta), delta by `error_mode`; C follows the true M."""
    nominal = nominal_params(cfg, dtype)
    if cfg.error_mode == "uniform":
        k_m, k_l, k_q = jax.random.split(key, 3)
        draw = lambda k, eps: jax.random.uniform(k, (3,), dtype, -1.0, 1.0) * eps
        d_m, d_l, d_q = draw(k_m, cfg.eps_mass), draw(k_l, cfg.eps_damp), draw(k_q, cfg.eps_damp)
    else:
        sign = 1.0 if cfg.error_mode == "plus" else -1.0
        d_m = jnp.full((3,), sign * cfg.eps_mass, dtype)
        d_l = d_q = jnp.full((3,), sign * cfg.eps_damp, dtype)
    return AUVParams(nominal.mass * (1 + d_m), nominal.damp_lin * (1 + d_l), nominal.damp_quad * (1 + d_q))


def saturate(tau, tau_max):
    """Clip thrust to +-tau_max per axis."""
    return jnp.clip(tau, -tau_max, tau_max)


def plant_step(cfg: PlantConfig, components, params: AUVParams, dparams, dstate, state: PlantState, tau_cmd, t, dt,
               substeps: int) -> PlantState:
    """Advance the true plant over one sample time with the command held (zero-order hold)."""
    tau_cmd = saturate(tau_cmd, column(cfg.tau_max, tau_cmd))
    lag = cfg.thrust_lag

    def f(time, x):
        eta, nu, tau = x
        c, s = cos_sin(eta[2])
        tau_now = tau if lag > 0 else tau_cmd
        d = dist.force(time, components, dparams, dstate)
        nu_cur = dist.current_body(c, s, components, dstate)
        tau_dot = (tau_cmd - tau) / lag if lag > 0 else jnp.zeros_like(tau)
        return rotate(c, s, nu), nu_dot(params, nu, tau_now, d, nu_cur), tau_dot

    eta, nu, tau = integrate(f, (state.eta, state.nu, state.tau), t, dt, substeps)
    return PlantState(eta, nu, tau if lag > 0 else tau_cmd)
