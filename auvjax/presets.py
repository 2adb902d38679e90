"""Every named configuration: the training presets (`python -m auvjax.train --preset NAME`) and the scenario presets
of the closed loop (`python -m auvjax.rollout --scenario NAME`), each a field-name -> value override of a config's
defaults (names are unique across the nested config), each written out in full.

Why each value was chosen, and what the paper leaves open: docs/design.md.
"""
from __future__ import annotations

from auvjax import config
from auvjax.trainer import TrainConfig

# Scenarios of the closed loop: the paper's (the defaults) and a realistic one. `realistic`'s sources (typical
# magnitudes quoted there, not one vehicle's calibrated sensor suite):
# - position: white 0.05 m per axis, no bias. Acoustic- or DVL-aided inertial navigation gives centimetre- to
#   decimetre-level fixes (Paull, Saeedi, Seto and Li, "AUV navigation and localization: a review", IEEE J. Oceanic
#   Eng. 39(1), 2014). A constant position offset is left at 0: no feedback can see it, it would add the same b^2
#   floor to every controller's MSE (`--eta-bias` sets one).
# - heading: white 0.01 rad (0.6 deg), bias 0.0087 rad (0.5 deg): the 0.5-1 deg accuracy of AHRS / magnetic heading
#   sensors in the same review.
# - velocity (DVL): white 0.01 m/s, bias 0.005 m/s: a Doppler velocity log's single-ping noise of about 1 cm/s and
#   its long-term accuracy of +-0.2% of the speed +-0.1 cm/s (Teledyne RDI Workhorse Navigator specification; 0.2%
#   of the circle's 2 m/s is 0.004 m/s).
# - yaw rate (gyro): white 0.002 rad/s, bias 0.0005 rad/s (about 0.1 deg/s noise and 100 deg/h bias: a MEMS-grade
#   rate gyro, Paull et al. 2014).
# - thrust: first-order lag 0.2 s (thruster time constants of 0.1-0.5 s, Yoerger, Cooke and Slotine, "The influence
#   of thruster dynamics on underwater vehicle behavior", IEEE J. Oceanic Eng. 15(3), 1990) and saturation at
#   (500 N, 4000 N, 50 N m): about 1.5x the oracle's peak thrust on the paper's circle in surge and sway (319 N,
#   2,693 N), 4x in yaw (12 N m, the disturbance alone). The paper gives no limits; these are sized to its vehicle.
# - an ocean current (the Gauss-Markov `current`, mean speed up to 0.2 m/s) beside the paper's d(t).
SCENARIOS: dict[str, dict] = {
    "paper": {},
    "realistic": {"sensor_noise": True, "eta_white": (0.05, 0.05, 0.01), "eta_bias": (0.0, 0.0, 0.0087),
                  "nu_white": (0.01, 0.01, 0.002), "nu_bias": (0.005, 0.005, 0.0005), "thrust_lag": 0.2,
                  "tau_max": (500.0, 4000.0, 50.0), "disturbance": "paper+current"},
}

# Training presets, applied on top of TrainConfig(). `threefry` "rolled" keeps JAX's threefry loop where the unrolled
# one (auvjax/threefry.py) would move a preset's committed float results at rounding.
PRESETS: dict[str, dict] = {
    # The default: the paper's model, disturbance, gains and reward, with what it leaves open chosen on validation
    # (docs/design.md: observation, clipping, CAPS, minibatch and target rate, min(Q1, Q2), the actor's rate).
    "paper": {"observation": "extended", "gamma": 0.95, "actor_hidden": (64, 64), "critic_hidden": (64, 64),
              "updates_per_step": 2, "episodes": 100, "num_chunks": 20, "max_grad_norm": 1.0,
              "caps_temporal": 0.1, "caps_spatial": 0.1, "batch_size": 128, "xi": 0.02, "actor_q": "min",
              "actor_lr": 3e-4},
    # The paper preset before the sample-efficiency and final-quality choices: TD3's published minibatch (256),
    # target rate (0.005) and Q1 actor, the paper's actor rate (5e-3); the Table 1, smoothness and robustness studies'.
    "paper-td3": {"observation": "extended", "gamma": 0.95, "actor_hidden": (64, 64), "critic_hidden": (64, 64),
                  "updates_per_step": 2, "episodes": 100, "num_chunks": 20, "max_grad_norm": 1.0,
                  "caps_temporal": 0.1, "caps_spatial": 0.1},
    # paper-td3 with the paper's literal state {x_d, y_d, psi_d, x, y, psi, u, v, r} as the observation.
    "paper-state": {"gamma": 0.95, "actor_hidden": (64, 64), "critic_hidden": (64, 64), "updates_per_step": 2,
                    "episodes": 100, "num_chunks": 20, "max_grad_norm": 1.0, "caps_temporal": 0.1,
                    "caps_spatial": 0.1},
    # One compensator for many paths: the relative observation with the disturbance observer's d_hat, a path drawn
    # per episode from the training families, 128x128 networks (docs/design.md, many paths).
    "paths": {"observation": "relative", "reference": "mix", "random_path": True, "estimate_disturbance": True,
              "dob_bandwidth": (10.0, 10.0, 10.0), "gamma": 0.95, "actor_hidden": (128, 128),
              "critic_hidden": (128, 128), "updates_per_step": 2, "episodes": 100, "num_chunks": 20,
              "max_grad_norm": 1.0, "caps_temporal": 0.1, "caps_spatial": 0.1, "threefry": "rolled"},
    # paper-td3's training in the realistic scenario (sensor noise, thrust limits and lag, a current).
    "realistic": {"observation": "extended", "gamma": 0.95, "actor_hidden": (64, 64), "critic_hidden": (64, 64),
                  "updates_per_step": 2, "episodes": 100, "num_chunks": 20, "max_grad_norm": 1.0,
                  "caps_temporal": 0.1, "caps_spatial": 0.1, **SCENARIOS["realistic"], "threefry": "rolled"},
    # Seconds, for smoke tests.
    "tiny": {"num_envs": 4, "episodes": 2, "horizon": 1.0, "actor_hidden": (16, 16), "critic_hidden": (16, 16),
             "batch_size": 16, "warmup_steps": 5, "num_chunks": 2, "buffer_size": 1000, "eval_rollouts": 4,
             "eval_horizon": 2.0},
}
DEFAULT_PRESET = "paper"


def preset_config(name: str) -> TrainConfig:
    """TrainConfig() with a preset's overrides applied."""
    base = TrainConfig()
    paths = config.field_paths(base)
    return config.apply_updates(base, {paths[k]: v for k, v in PRESETS[name].items()})
