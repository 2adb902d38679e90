"""TD3 networks: a deterministic tanh actor and a twin (ensemble-of-two) Q critic, in flax.linen."""
from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

# Variance scale of the actor's last-layer init: kernel ~ U(+-sqrt(3 * scale / fan_in)), so the pre-tanh output
# has std ~ 1e-3 x the rms hidden activation whatever the width. An untrained actor thus outputs ~0 and a
# compensator added on top of a working controller starts out as a no-op.
ACTOR_OUT_INIT_SCALE = 1e-6


class Actor(nn.Module):
    """Deterministic policy: relu MLP with a tanh head, actions in [-1, 1]^action_dim (normalised units)."""

    hidden: Sequence[int]
    action_dim: int
    near_zero_out: bool = True  # False: flax's default init of the output layer (as sbx and SB3 do)

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        """Map observations (..., obs_dim) to actions (..., action_dim) in [-1, 1]."""
        x = obs
        for i, width in enumerate(self.hidden):
            x = nn.relu(nn.Dense(width, name=f"hidden_{i}")(x))
        out_init = {"kernel_init": nn.initializers.variance_scaling(ACTOR_OUT_INIT_SCALE, "fan_in", "uniform"),
                    "bias_init": nn.initializers.zeros} if self.near_zero_out else {}
        return jnp.tanh(nn.Dense(self.action_dim, name="out", **out_init)(x))


class QNetwork(nn.Module):
    """One state-action value MLP on concat(obs, action), returning Q of shape (...,); with `layer_norm` each hidden
    layer is Dense -> LayerNorm -> relu (the normalised critic of e.g. Ball et al. 2023, RLPD)."""

    hidden: Sequence[int]
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        """Q(obs, action) with the trailing unit axis squeezed away."""
        x = jnp.concatenate([obs, action], axis=-1)
        for i, width in enumerate(self.hidden):
            x = nn.Dense(width, name=f"hidden_{i}")(x)
            if self.layer_norm:
                x = nn.LayerNorm(name=f"norm_{i}")(x)
            x = nn.relu(x)
        return nn.Dense(1, name="out")(x)[..., 0]


class DoubleCritic(nn.Module):
    """Twin Q critic: two independent `QNetwork`s as an `nn.vmap` ensemble of size 2.

    Parameters carry a leading ensemble axis of length 2 (index 0 is Q1, index 1 is Q2), initialised with
    separate rngs; both members see the same inputs.
    """

    hidden: Sequence[int]
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Return (q1, q2), each of shape obs.shape[:-1]."""
        ensemble = nn.vmap(
            QNetwork,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=2,
        )
        q = ensemble(self.hidden, self.layer_norm, name="ensemble")(obs, action)
        return q[0], q[1]
