"""Scenario presets of the closed loop (`auvjax.presets.SCENARIOS`: `paper`, the defaults, and `realistic`, sensor
noise, thrust limits and lag, an ocean current, with its sources) applied to a config."""
from __future__ import annotations

from auvjax.config import apply_updates, field_paths
from auvjax.presets import SCENARIOS

__all__ = ["SCENARIOS", "with_scenario"]


def with_scenario(cfg, name: str):
    """`cfg` (any config that nests a SimConfig) with the scenario's overrides applied."""
    paths = field_paths(cfg)
    return apply_updates(cfg, {paths[k]: v for k, v in SCENARIOS[name].items()})
