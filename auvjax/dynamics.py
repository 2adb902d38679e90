"""3-DOF horizontal-plane AUV dynamics (paper eqs. 1-3) in elementwise structure-of-arrays form.

Vectors are arrays whose first axis holds the three components (eta = [x, y, psi], nu = [u, v, r],
tau = [X, Y, N]); any trailing axes are batch axes, so one rollout (3,) and a batch (3, N) run the same code,
and a batched step is a handful of fused elementwise loops over N. No 3x3 matrix is formed on the hot path:
`J`, `m2c` and `Dmtrx` build the matrices for tests and analysis, `rotate`, `coriolis` and `Dnu`
compute the same products component by component.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

# Paper, section 4.
PAPER_MASS = (216.6, 593.2, 28.7)
PAPER_DAMP_LIN = (26.9, 35.8, 3.5)
PAPER_DAMP_QUAD = (100.3, 503.8, 76.9)


@struct.dataclass
class AUVParams:
    """Diagonal inertia M = diag(Mx, My, Mpsi), linear damping (Xu, Yv, Nr), quadratic damping (Du, Dv, Dr)."""

    mass: jax.Array
    damp_lin: jax.Array
    damp_quad: jax.Array


def make_params(mass=PAPER_MASS, damp_lin=PAPER_DAMP_LIN, damp_quad=PAPER_DAMP_QUAD, dtype=jnp.float32) -> AUVParams:
    """AUVParams from three coefficient triples (defaults: the paper's nominal model)."""
    return AUVParams(jnp.asarray(mass, dtype), jnp.asarray(damp_lin, dtype), jnp.asarray(damp_quad, dtype))


def column(vec, like):
    """Reshape a per-axis constant (3,) to broadcast against `like` of shape (3, *batch)."""
    vec = jnp.asarray(vec, like.dtype)
    return vec.reshape(vec.shape + (1,) * (like.ndim - vec.ndim))


def columns(params: AUVParams, like) -> AUVParams:
    """AUVParams whose (3,) coefficients broadcast against `like` of shape (3, *batch)."""
    return jax.tree.map(lambda p: column(p, like), params)


def ssa(angle):
    """Smallest signed angle: wrap to [-pi, pi) (floor-based: cheaper than a float modulo)."""
    two_pi = 2 * jnp.pi
    return angle - two_pi * jnp.floor((angle + jnp.pi) / two_pi)


# cos_sin in float32: Cephes' single-precision minimax polynomials for sin and cos on [-pi/4, pi/4], after a
# Cody-Waite reduction psi = k pi/2 + r with pi/2 split in three parts (exact for |k| < 2^16). It is a few
# multiply-adds and selects that XLA vectorises; XLA:CPU's jnp.cos and jnp.sin are several times slower per element,
# and the closed loop needs them at every Runge-Kutta stage (the change alone made the rollout about 2x faster on
# one device at N = 4096; README, Performance).
_SIN_COEF = (-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1)
_COS_COEF = (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2)
_HALF_PI_PARTS = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)


def _horner(coef, z):
    acc = coef[0]
    for c in coef[1:]:
        acc = acc * z + c
    return acc


def cos_sin(psi):
    """(cos psi, sin psi): float32 by a vectorised polynomial (abs error < 2e-7 for |psi| < 1e4), else jnp.cos/sin."""
    psi = jnp.asarray(psi)
    if psi.dtype != jnp.float32:
        return jnp.cos(psi), jnp.sin(psi)
    k = jnp.round(psi * (2 / jnp.pi))
    r = psi
    for part in _HALF_PI_PARTS:
        r = r - k * part
    z = r * r
    sin_r = r + r * z * _horner(_SIN_COEF, z)
    cos_r = 1 - 0.5 * z + z * z * _horner(_COS_COEF, z)
    quadrant = k - 4 * jnp.floor(0.25 * k)  # k mod 4: psi = k pi/2 + r
    odd = (quadrant == 1) | (quadrant == 3)
    c = jnp.where(odd, sin_r, cos_r)
    s = jnp.where(odd, cos_r, sin_r)
    return jnp.where((quadrant == 1) | (quadrant == 2), -c, c), jnp.where(quadrant >= 2, -s, s)


def J(psi):
    """Rotation matrix J(psi) from body to earth frame (eq. 2), shape (3, 3, ...)."""
    c, s = cos_sin(psi)
    o, z = jnp.ones_like(psi), jnp.zeros_like(psi)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def rotate(c, s, vec):
    """J(psi) @ vec, given c = cos(psi) and s = sin(psi)."""
    return jnp.stack([c * vec[0] - s * vec[1], s * vec[0] + c * vec[1], vec[2]])


def rotate_T(c, s, vec):
    """J(psi)^T @ vec (earth to body), given c = cos(psi) and s = sin(psi)."""
    return jnp.stack([c * vec[0] + s * vec[1], -s * vec[0] + c * vec[1], vec[2]])


def m2c(mass, nu):
    """Coriolis-centripetal matrix C(nu) of a diagonal M (eq. 3, Fossen's m2c), shape (3, 3, ...)."""
    u, v = nu[0], nu[1]
    z = jnp.zeros_like(u)
    mx, my = mass[0], mass[1]
    return jnp.stack([jnp.stack([z, z, -my * v]), jnp.stack([z, z, mx * u]), jnp.stack([my * v, -mx * u, z])])


def coriolis(mass, nu):
    """C(nu) nu without forming C: [-My v r, Mx u r, (My - Mx) u v] (the last is the Munk moment)."""
    u, v, r = nu[0], nu[1], nu[2]
    return jnp.stack([-mass[1] * v * r, mass[0] * u * r, (mass[1] - mass[0]) * u * v])


def Dmtrx(params: AUVParams, nu):
    """Damping matrix D(nu) = diag(lin) + diag(quad * |nu|), shape (3, 3, ...)."""
    d = params.damp_lin + params.damp_quad * jnp.abs(nu)
    z = jnp.zeros_like(d[0])
    return jnp.stack([jnp.stack([d[0], z, z]), jnp.stack([z, d[1], z]), jnp.stack([z, z, d[2]])])


def Dnu(params: AUVParams, nu):
    """D(nu) nu without forming D."""
    return (params.damp_lin + params.damp_quad * jnp.abs(nu)) * nu


def hydro(params: AUVParams, nu):
    """C(nu) nu + D(nu) nu: the model's velocity-dependent forces."""
    return coriolis(params.mass, nu) + Dnu(params, nu)


def nu_dot(params: AUVParams, nu, tau, d, nu_current=None):
    """Body-frame acceleration from M nu_dot + C(nu_r) nu_r + D(nu_r) nu_r = tau + d, with nu_r = nu - nu_current."""
    nu_r = nu if nu_current is None else nu - nu_current
    return (tau + d - hydro(params, nu_r)) / params.mass


def kinetic_energy(params: AUVParams, nu):
    """Kinetic energy 1/2 nu' M nu."""
    return 0.5 * jnp.sum(params.mass * nu * nu, axis=0)


def rk4(f, x, t, h):
    """One classical Runge-Kutta step of x' = f(t, x) over h; x is any pytree."""
    add = lambda a, b, w: jax.tree.map(lambda p, q: p + w * q, a, b)
    k1 = f(t, x)
    k2 = f(t + 0.5 * h, add(x, k1, 0.5 * h))
    k3 = f(t + 0.5 * h, add(x, k2, 0.5 * h))
    k4 = f(t + h, add(x, k3, h))
    return jax.tree.map(lambda x0, a, b, c, d: x0 + (h / 6) * (a + 2 * b + 2 * c + d), x, k1, k2, k3, k4)


def integrate(f, x, t, dt, substeps: int):
    """Advance x' = f(t, x) over dt with `substeps` RK4 steps (substeps is static)."""
    h = dt / substeps
    if substeps == 1:
        return rk4(f, x, t, h)
    return jax.lax.fori_loop(0, substeps, lambda i, xi: rk4(f, xi, t + i * h, h), x)
