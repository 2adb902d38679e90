"""A plain NumPy reference of the closed loop: the nominal backstepping law driving the RK4 plant, one step at a time.

This is the readable, loop-per-step counterpart of `auvjax.rollout.make_rollout` for the benchmark's case
(paper disturbance d(t), circle reference, start on the reference, zero-order hold over the sample time).
It is batched over N rollouts the same way: every vector is an array of shape (3, N), components first.
`auvjax.bench sim` times it against JAX and checks that both give the same trajectory.

    python experiments/numpy_reference.py        # runs 4 rollouts and prints their MSE
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Paper, section 4: inertia (with added mass), linear and quadratic damping.
PAPER_MASS = (216.6, 593.2, 28.7)
PAPER_DAMP_LIN = (26.9, 35.8, 3.5)
PAPER_DAMP_QUAD = (100.3, 503.8, 76.9)


@dataclass
class Model:
    """M = diag(mass), D(nu) = diag(damp_lin + damp_quad |nu|); each field (3,) or (3, N)."""

    mass: np.ndarray
    damp_lin: np.ndarray
    damp_quad: np.ndarray

    @classmethod
    def nominal(cls, dtype=np.float32) -> "Model":
        """The paper's nominal model as (3, 1) columns."""
        col = lambda v: np.asarray(v, dtype)[:, None]
        return cls(col(PAPER_MASS), col(PAPER_DAMP_LIN), col(PAPER_DAMP_QUAD))


@dataclass
class Settings:
    """The loop's knobs (the defaults are auvjax's SimConfig defaults with an on-reference start)."""

    dt: float = 0.1
    radius: float = 20.0
    omega: float = 0.1
    heading_offset: float = 0.0  # 0: the paper's circle (psi_d = omega t); pi/2: the tangent circle
    k1: tuple = (1.0, 1.0, 1.0)
    k2: tuple = (0.01, 0.01, 0.01)
    kv: tuple = (1.0, 1.0, 1.0)
    paper_gain: float = 1.0
    nu_max: float = 20.0
    err_max: float = 500.0


# --- kinematics and the vehicle model ------------------------------------------------------------------------

def ssa(angle):
    """Wrap an angle to [-pi, pi)."""
    return np.mod(angle + np.pi, 2 * np.pi) - np.pi


def rotate(c, s, v):
    """J(psi) v: body frame to earth frame."""
    return np.stack([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def rotate_T(c, s, v):
    """J(psi)^T v: earth frame to body frame."""
    return np.stack([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])


def hydro(model: Model, nu):
    """C(nu) nu + D(nu) nu for a diagonal M (Coriolis with the Munk moment, linear plus quadratic damping)."""
    u, v, r = nu
    mx, my = model.mass[0], model.mass[1]
    coriolis = np.stack([-my * v * r, mx * u * r, (my - mx) * u * v])
    return coriolis + (model.damp_lin + model.damp_quad * np.abs(nu)) * nu


def paper_disturbance(t, gain, like):
    """d(t) = gain [200 sin t, 600 cos t, 10 sin t + 10 cos t], broadcast to the shape of `like`."""
    s, c = np.sin(t), np.cos(t)
    d = np.asarray([200 * s, 600 * c, 10 * s + 10 * c], like.dtype) * like.dtype.type(gain)
    return np.broadcast_to(d[:, None], like.shape)


# --- reference and controller ---------------------------------------------------------------------------------

def circle(t, cfg: Settings, dtype):
    """eta_d, eta_d_dot, eta_d_ddot of the circle at time t, each (3, 1)."""
    R, w = cfg.radius, cfg.omega
    c, s = np.cos(w * t), np.sin(w * t)
    eta = [R * c, R * s, w * t + cfg.heading_offset]
    eta_dot = [-R * w * s, R * w * c, w]
    eta_ddot = [-R * w * w * c, -R * w * w * s, 0.0]
    return tuple(np.asarray(v, dtype)[:, None] for v in (eta, eta_dot, eta_ddot))


def virtual_control(eta, nu, z, ref, k1, k2):
    """Error e = eta - eta_d (heading wrapped), nu_c = J^T (eta_d_dot - k1 e - k2 z) and its exact rate."""
    eta_d, eta_d_dot, eta_d_ddot = ref
    c, s = np.cos(eta[2]), np.sin(eta[2])
    e = np.stack([eta[0] - eta_d[0], eta[1] - eta_d[1], ssa(eta[2] - eta_d[2])])
    w = eta_d_dot - k1 * e - k2 * z
    e_dot = rotate(c, s, nu) - eta_d_dot            # along eta_dot = J(psi) nu
    w_dot = eta_d_ddot - k1 * e_dot - k2 * e        # z_dot = e
    r = nu[2]
    dJT_w = r * np.stack([-s * w[0] + c * w[1], -c * w[0] - s * w[1], np.zeros_like(w[2])])
    return e, rotate_T(c, s, w), dJT_w + rotate_T(c, s, w_dot)


def backstepping(model: Model, nu, nu_c, nu_c_dot, kv):
    """tau = M (nu_c_dot - kv (nu - nu_c)) + C(nu) nu + D(nu) nu on the controller's (nominal) model."""
    return model.mass * (nu_c_dot - kv * (nu - nu_c)) + hydro(model, nu)


# --- the plant ----------------------------------------------------------------------------------------------

def plant_rates(t, eta, nu, tau, plant: Model, gain):
    """eta_dot = J(psi) nu, nu_dot = M^-1 (tau + d(t) - C(nu) nu - D(nu) nu) on the true plant."""
    c, s = np.cos(eta[2]), np.sin(eta[2])
    d = paper_disturbance(t, gain, nu)
    return rotate(c, s, nu), (tau + d - hydro(plant, nu)) / plant.mass


def rk4_step(t, eta, nu, tau, plant: Model, gain, h):
    """One classical Runge-Kutta step over h with tau held."""
    k1e, k1n = plant_rates(t, eta, nu, tau, plant, gain)
    k2e, k2n = plant_rates(t + h / 2, eta + h / 2 * k1e, nu + h / 2 * k1n, tau, plant, gain)
    k3e, k3n = plant_rates(t + h / 2, eta + h / 2 * k2e, nu + h / 2 * k2n, tau, plant, gain)
    k4e, k4n = plant_rates(t + h, eta + h * k3e, nu + h * k3n, tau, plant, gain)
    return (eta + h / 6 * (k1e + 2 * k2e + 2 * k3e + k4e),
            nu + h / 6 * (k1n + 2 * k2n + 2 * k3n + k4n))


# --- the closed loop ------------------------------------------------------------------------------------------

def initial_state(cfg: Settings, n: int, dtype=np.float32):
    """On the reference at t = 0 with the reference's body velocity; zero integral."""
    eta_d, eta_d_dot, _ = circle(0.0, cfg, dtype)
    c, s = np.cos(eta_d[2]), np.sin(eta_d[2])
    eta = np.repeat(eta_d, n, axis=1)
    nu = np.repeat(rotate_T(c, s, eta_d_dot), n, axis=1)
    return eta, nu, np.zeros((3, n), dtype)


def simulate(plant: Model, steps: int, cfg: Settings = Settings(), n: int | None = None, dtype=np.float32,
             record: bool = False):
    """Run the closed loop for `steps` samples on N rollouts (N from `plant`'s batch axis unless given).

    Returns a dict with per-rollout `mse` (3, N), `diverged` (N,) and, with record=True, `eta` and `nu`
    histories (steps, 3, N) sampled at the start of every step (as auvjax's Trace).
    """
    n = n if n is not None else plant.mass.shape[-1]
    nominal = Model.nominal(dtype)
    k1, k2, kv = (np.asarray(k, dtype)[:, None] for k in (cfg.k1, cfg.k2, cfg.kv))
    dt = dtype(cfg.dt)
    eta, nu, z = initial_state(cfg, n, dtype)
    diverged = np.zeros(n, bool)
    sq = np.zeros((3, n), dtype)
    hist_eta, hist_nu = [], []
    for k in range(steps):
        t = k * cfg.dt
        if record:
            hist_eta.append(eta.copy())
            hist_nu.append(nu.copy())
        # measure and control
        e, nu_c, nu_c_dot = virtual_control(eta, nu, z, circle(t, cfg, dtype), k1, k2)
        tau = backstepping(nominal, nu, nu_c, nu_c_dot, kv)
        sq += e * e
        # advance the true plant with tau held over the sample time
        eta_new, nu_new = rk4_step(dtype(t), eta, nu, tau, plant, cfg.paper_gain, dt)
        z_new = z + dt * e
        # a rollout that goes bad is flagged and frozen from then on
        finite = np.all(np.isfinite(eta_new), axis=0) & np.all(np.isfinite(nu_new), axis=0)
        too_fast = np.any(np.abs(nu_new) > cfg.nu_max, axis=0)
        too_far = np.hypot(e[0], e[1]) > cfg.err_max
        diverged = diverged | ~finite | too_fast | too_far
        keep = diverged[None, :]
        eta, nu, z = np.where(keep, eta, eta_new), np.where(keep, nu, nu_new), np.where(keep, z, z_new)
    out = {"mse": sq / steps, "diverged": diverged}
    if record:
        out["eta"], out["nu"] = np.stack(hist_eta), np.stack(hist_nu)
    return out


def random_plants(rng, n, eps_mass=0.1, eps_damp=0.25, dtype=np.float32) -> Model:
    """N true plants: every nominal coefficient times (1 + U(-eps, eps))."""
    nom = Model.nominal(dtype)
    draw = lambda eps: (1 + rng.uniform(-eps, eps, (3, n))).astype(dtype)
    return Model(nom.mass * draw(eps_mass), nom.damp_lin * draw(eps_damp), nom.damp_quad * draw(eps_damp))


if __name__ == "__main__":
    result = simulate(random_plants(np.random.default_rng(0), 4), steps=1000)
    print("per-rollout MSE (x, y, psi):")
    print(result["mse"].T)
    print("diverged:", result["diverged"])
