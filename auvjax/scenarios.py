"""Scenario presets of the closed loop: `paper` (the defaults) and `realistic` (sensor noise, thrust limits and lag,
an ocean current), as field-name -> value overrides of a config (names are unique across the nested config).

`realistic`, with its sources (typical magnitudes quoted there, not one vehicle's calibrated sensor suite):
- position: white 0.05 m per axis, no bias. Acoustic- or DVL-aided inertial navigation gives centimetre- to
  decimetre-level fixes (Paull, Saeedi, Seto and Li, "AUV navigation and localization: a review", IEEE J. Oceanic
  Eng. 39(1), 2014). A constant position offset is left at 0: no feedback can see it, it would add the same b^2
  floor to every controller's MSE (`--eta-bias` sets one).
- heading: white 0.01 rad (0.6 deg), bias 0.0087 rad (0.5 deg): the 0.5-1 deg accuracy of AHRS / magnetic heading
  sensors in the same review.
- velocity (DVL): white 0.01 m/s, bias 0.005 m/s: a Doppler velocity log's single-ping noise of about 1 cm/s and its
  long-term accuracy of +-0.2% of the speed +-0.1 cm/s (Teledyne RDI Workhorse Navigator specification; 0.2% of
  the circle's 2 m/s is 0.004 m/s).
- yaw rate (gyro): white 0.002 rad/s, bias 0.0005 rad/s (about 0.1 deg/s noise and 100 deg/h bias: a MEMS-grade
  rate gyro, Paull et al. 2014).
- thrust: first-order lag 0.2 s (thruster time constants of 0.1-0.5 s, Yoerger, Cooke and Slotine, "The influence
  of thruster dynamics on underwater vehicle behavior", IEEE J. Oceanic Eng. 15(3), 1990) and saturation at
  (500 N, 4000 N, 50 N m): about 1.5x the oracle's peak thrust on the paper's circle in surge and sway (319 N,
  2,693 N), 4x in yaw (12 N m, the disturbance alone). The paper gives no limits; these are sized to its vehicle.
- an ocean current (the Gauss-Markov `current`, mean speed up to 0.2 m/s) beside the paper's d(t).
"""
from __future__ import annotations

from auvjax.config import apply_updates, field_paths

SCENARIOS: dict[str, dict] = {
    "paper": {},
    "realistic": {"sensor_noise": True, "eta_white": (0.05, 0.05, 0.01), "eta_bias": (0.0, 0.0, 0.0087),
                  "nu_white": (0.01, 0.01, 0.002), "nu_bias": (0.005, 0.005, 0.0005), "thrust_lag": 0.2,
                  "tau_max": (500.0, 4000.0, 50.0), "disturbance": "paper+current"},
}


def with_scenario(cfg, name: str):
    """`cfg` (any config that nests a SimConfig) with the scenario's overrides applied."""
    paths = field_paths(cfg)
    return apply_updates(cfg, {paths[k]: v for k, v in SCENARIOS[name].items()})
