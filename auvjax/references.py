"""Desired trajectories eta_d(t) with analytic first and second derivatives: one configured path, or a path drawn
per rollout.

A path is a family (FAMILIES) with a size, a rate, a speed and shape numbers in [0, 1), drawn in its own frame and
placed in the earth frame by a rotation and an origin (`Path`). Every family is an analytic curve; the heading is the
paper's psi_d = omega t on `circle` and the direction of motion (tangent) on every other family. `reference`
evaluates the configured path, shared by every rollout, or each rollout's own `Path` (batch on the last axis): a
batch that mixes families is one program, each family's analytic form selected by a mask on the family index.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from auvjax.config import field
from auvjax.dynamics import column, rotate

FAMILIES = ("circle", "tangent-circle", "lemniscate", "line", "zigzag", "lawnmower", "spiral", "wander")
REFERENCES = FAMILIES + ("mix",)
TRAINING_FAMILIES = "circle+tangent-circle+lemniscate+line+zigzag"
NUM_SHAPE = 8  # shape numbers per path (zigzag leg angle, lawnmower spacing, spiral growth, wander's 8 numbers)


@struct.dataclass
class ReferenceConfig:
    """Which path to follow: a fixed one (size, rate, speed below), or one drawn per rollout."""

    reference: str = field("circle", "desired trajectory: circle (paper, psi_d = omega t), tangent-circle, lemniscate, "
                           "line, zigzag (legs across a course, turns of twice the leg angle), lawnmower (parallel "
                           "legs, 180 degree turns), spiral (outward), wander (a smooth random path: random "
                           "sinusoids across a course), or mix (a family drawn per rollout from --families)",
                           static=True, choices=REFERENCES)
    families: str = field(TRAINING_FAMILIES, "the families a mix reference draws from, uniformly per rollout, "
                          "'+'-joined", static=True)
    random_path: bool = field(False, "draw every rollout's path: size ~ U(--size-range), speed ~ U(--speed-range), "
                              "rate = +-speed / size (direction at random), rotation ~ U(-pi, pi), shape numbers ~ "
                              "U(0, 1); otherwise --radius, --omega, --line-speed, --line-heading and shape 0.5",
                              static=True)
    radius: float = field(20.0, "size of the fixed path: circle radius / lemniscate half-width / zigzag leg length / "
                          "lawnmower half leg / spiral start radius / wander length scale [m]", low=0.1, high=1e4)
    omega: float = field(0.1, "angular rate of the fixed circle / lemniscate / lawnmower / spiral [rad/s]",
                         low=1e-4, high=10.0)
    line_speed: float = field(1.0, "speed of the fixed line / zigzag / wander along its course [m/s]", low=0.0,
                              high=50.0)
    line_heading: float = field(0.0, "rotation of the fixed path (the line's course) [rad]", low=-10.0, high=10.0)
    size_range: tuple = field((10.0, 30.0), "--random-path: range of the path size [m]", low=0.1, high=1e4)
    speed_range: tuple = field((0.5, 2.0), "--random-path: range of the speed along the path [m/s]", low=0.01,
                               high=50.0)


@struct.dataclass
class Path:
    """One rollout's path: family index into FAMILIES, size [m], rate [rad/s], speed [m/s], shape numbers
    (NUM_SHAPE,), rotation [rad] and origin (2,) [m] of its frame in the earth frame."""

    family: jax.Array
    size: jax.Array
    rate: jax.Array
    speed: jax.Array
    shape: jax.Array
    rotation: jax.Array
    origin: jax.Array


def parse_families(text: str) -> tuple[str, ...]:
    """The families of a '+'-joined list; ValueError naming what is allowed."""
    names = tuple(text.split("+"))
    if not text or any(n not in FAMILIES for n in names) or len(set(names)) != len(names):
        raise ValueError(f"distinct names from {'+'.join(FAMILIES)} joined by '+'")
    return names


def drawn(cfg: ReferenceConfig) -> bool:
    """Whether each rollout draws its own path (a mix, or --random-path)."""
    return cfg.reference == "mix" or cfg.random_path


def candidates(cfg: ReferenceConfig) -> tuple[str, ...]:
    """The families a rollout of this config may follow."""
    return parse_families(cfg.families) if cfg.reference == "mix" else (cfg.reference,)


def fixed_path(cfg: ReferenceConfig, dtype=jnp.float32) -> Path:
    """The configured path (--radius, --omega, --line-speed, --line-heading, shape 0.5), unbatched."""
    a = lambda v: jnp.asarray(v, dtype)
    return Path(jnp.asarray(FAMILIES.index(candidates(cfg)[0]), jnp.int32), a(cfg.radius), a(cfg.omega),
                a(cfg.line_speed), jnp.full((NUM_SHAPE,), 0.5, dtype), a(cfg.line_heading), jnp.zeros(2, dtype))


def draw_path(key, cfg: ReferenceConfig, dtype=jnp.float32) -> Path:
    """One rollout's path: the family uniformly from `candidates`, its numbers from the ranges (--random-path) or the
    fixed fields."""
    k_fam, k_size, k_speed, k_dir, k_shape, k_rot = jax.random.split(key, 6)
    names = candidates(cfg)
    family = jnp.asarray([FAMILIES.index(n) for n in names], jnp.int32)[jax.random.randint(k_fam, (), 0, len(names))]
    path = fixed_path(cfg, dtype).replace(family=family)
    if not cfg.random_path:
        return path
    uniform = lambda k, bounds: jax.random.uniform(k, (), dtype, bounds[0], bounds[1])
    size, speed = uniform(k_size, cfg.size_range), uniform(k_speed, cfg.speed_range)
    sign = jnp.where(jax.random.bernoulli(k_dir), 1.0, -1.0).astype(dtype)
    return path.replace(size=size, rate=sign * speed / size, speed=speed,
                        shape=jax.random.uniform(k_shape, (NUM_SHAPE,), dtype),
                        rotation=uniform(k_rot, (-jnp.pi, jnp.pi)))


def _tangent(p0, p1, p2, p3):
    """(eta, eta_dot, eta_ddot) of a planar curve with derivatives p0..p3 (each (x, y)), heading along the motion:
    psi = atan2(y', x'), psi' = (x' y'' - y' x'') / |p'|^2 and its derivative."""
    (x, y), (x1, y1), (x2, y2), (x3, y3) = p0, p1, p2, p3
    num, den = x1 * y2 - y1 * x2, x1 * x1 + y1 * y1
    num_dot, den_dot = x1 * y3 - y1 * x3, 2 * (x1 * x2 + y1 * y2)
    psi = jnp.arctan2(y1, x1)
    psi1 = num / den
    psi2 = (num_dot * den - num * den_dot) / (den * den)
    return jnp.stack([x, y, psi]), jnp.stack([x1, y1, psi1]), jnp.stack([x2, y2, psi2])


def _circle(t, p: Path, tangent: bool):
    """x = R cos(w t), y = R sin(w t); psi = w t (paper: sideways) or w t + sign(w) pi / 2 (tangent)."""
    R, w = p.size, p.rate
    c, s = jnp.cos(w * t), jnp.sin(w * t)
    z = jnp.zeros_like(c)
    offset = jnp.sign(w) * (jnp.pi / 2) if tangent else 0.0
    eta = jnp.stack([R * c, R * s, w * t + offset])
    eta_dot = jnp.stack([-R * w * s, R * w * c, z + w])
    eta_ddot = jnp.stack([-R * w * w * c, -R * w * w * s, z])
    return eta, eta_dot, eta_ddot


def _lemniscate(t, p: Path):
    """Gerono's lemniscate x = R sin(w t), y = (R / 2) sin(2 w t)."""
    R, w = p.size, p.rate
    s1, c1 = jnp.sin(w * t), jnp.cos(w * t)
    s2, c2 = jnp.sin(2 * w * t), jnp.cos(2 * w * t)
    return _tangent((R * s1, 0.5 * R * s2), (R * w * c1, R * w * c2), (-R * w**2 * s1, -2 * R * w**2 * s2),
                    (-R * w**3 * c1, -4 * R * w**3 * c2))


def _line(t, p: Path):
    """x = U t along the frame's x axis, psi = 0."""
    U = p.speed
    z = jnp.zeros_like(t * U)
    return jnp.stack([U * t, z, z]), jnp.stack([z + U, z, z]), jnp.stack([z, z, z])


def _harmonics(t, terms):
    """(f, f', f'', f''') of f(t) = sum of a sin(k t) over `terms` = ((a, k), ...)."""
    out = [0.0, 0.0, 0.0, 0.0]
    for a, k in terms:
        s, c = jnp.sin(k * t), jnp.cos(k * t)
        for n, v in enumerate((a * s, a * k * c, -a * k * k * s, -a * k**3 * c)):
            out[n] = out[n] + v
    return out


def _zigzag(t, p: Path):
    """Legs of along-track length R at leg angle 15-40 degrees (shape 0) across the course, flown at speed U along
    it: a triangle wave in y by its first two harmonics, x = U t."""
    U, R = p.speed, p.size
    w = jnp.pi * U / R
    amp = 0.5 * R * jnp.tan(jnp.deg2rad(15.0 + 25.0 * p.shape[0]))
    c = 8.0 / jnp.pi**2
    y = _harmonics(t, ((c * amp, w), (-c * amp / 9.0, 3.0 * w)))
    z = jnp.zeros_like(y[0])
    return _tangent((U * t + z, y[0]), (U + z, y[1]), (z, y[2]), (z, y[3]))


def _lawnmower(t, p: Path):
    """A survey: legs along x of length 2R joined by 180 degree turns, x = R sin(w t), y = B (w t - sin cos),
    leg spacing B pi = R (0.25 + 0.25 shape 0)."""
    R, w = p.size, p.rate
    B = R * (0.25 + 0.25 * p.shape[0]) / jnp.pi
    s, c = jnp.sin(w * t), jnp.cos(w * t)
    s2, c2 = 2 * s * c, c * c - s * s  # sin(2 w t), cos(2 w t)
    # y = B (w t - sin(2 w t) / 2): y' = B w (1 - cos 2wt), y'' = 2 B w^2 sin 2wt, y''' = 4 B w^3 cos 2wt
    return _tangent((R * s, B * (w * t - 0.5 * s2)), (R * w * c, B * w * (1 - c2)), (-R * w * w * s, 2 * B * w * w * s2),
                    (-R * w**3 * c, 4 * B * w**3 * c2))


def _spiral(t, p: Path):
    """An outward spiral r = R + k t at angle w t, k = U (0.03 + 0.05 shape 0)."""
    R, w = p.size, p.rate
    k = p.speed * (0.03 + 0.05 * p.shape[0])
    r = R + k * t
    c, s = jnp.cos(w * t), jnp.sin(w * t)
    # d^n/dt^n of r e^{i w t}: (r (i w)^n + n k (i w)^(n-1)) e^{i w t}
    return _tangent((r * c, r * s), (k * c - r * w * s, k * s + r * w * c),
                    (-2 * k * w * s - r * w * w * c, 2 * k * w * c - r * w * w * s),
                    (-3 * k * w * w * c + r * w**3 * s, -3 * k * w * w * s - r * w**3 * c))


def _wander(t, p: Path):
    """A smooth random path: x = U t + a1 sin(w1 t + f1), y = a2 sin(w2 t + f2) + a3 sin(w3 t + f3); frequencies
    around U / R, amplitudes and phases from the shape numbers; x' >= 0.7 U, so the course never turns back."""
    U, R = p.speed, p.size
    w0 = U / R
    sh = [p.shape[i] for i in range(NUM_SHAPE)]
    w1, w2, w3 = w0 * (0.5 + sh[0]), w0 * (0.5 + sh[1]), w0 * (1.5 + sh[2])
    a1, a2, a3 = 0.3 * U / w1, R * (0.2 + 0.3 * sh[3]), R * (0.1 + 0.1 * sh[4])
    x = _harmonics(t + 2 * jnp.pi * sh[5] / w1, ((a1, w1),))
    y2 = _harmonics(t + 2 * jnp.pi * sh[6] / w2, ((a2, w2),))
    y3 = _harmonics(t + 2 * jnp.pi * sh[7] / w3, ((a3, w3),))
    return _tangent((U * t + x[0], y2[0] + y3[0]), (U + x[1], y2[1] + y3[1]), (x[2], y2[2] + y3[2]),
                    (x[3], y2[3] + y3[3]))


_FORMS = {"circle": lambda t, p: _circle(t, p, False), "tangent-circle": lambda t, p: _circle(t, p, True),
          "lemniscate": _lemniscate, "line": _line, "zigzag": _zigzag, "lawnmower": _lawnmower, "spiral": _spiral,
          "wander": _wander}


def _place(local, p: Path):
    """Rotate a path's (eta, eta_dot, eta_ddot) from its frame into the earth frame and move it to its origin."""
    c, s = jnp.cos(p.rotation), jnp.sin(p.rotation)
    eta, eta_dot, eta_ddot = (rotate(c, s, v) for v in local)
    return eta + column(jnp.stack([p.origin[0], p.origin[1], p.rotation]), eta), eta_dot, eta_ddot


def reference(t, cfg: ReferenceConfig, path: Path | None = None):
    """(eta_d, eta_d_dot, eta_d_ddot) at time t, each with the components first: the configured path, or the
    rollouts' own `path` (any of `candidates(cfg)`; with the batch last, the result is (3, N))."""
    if cfg.reference not in REFERENCES:
        raise ValueError(f"reference must be one of {REFERENCES}, got {cfg.reference!r}")
    names = candidates(cfg)
    if path is None:
        if drawn(cfg):
            raise ValueError("a drawn reference (mix or random_path) needs each rollout's path")
        path = fixed_path(cfg, jnp.result_type(t, jnp.float32))
    forms = [_FORMS[n](t, path) for n in names]
    local = forms[0]
    for name, form in zip(names[1:], forms[1:]):  # the masked sum over the candidate families (static, unrolled)
        pick = path.family == FAMILIES.index(name)
        local = tuple(jnp.where(pick, new, old) for new, old in zip(form, local))
    return _place(local, path)
