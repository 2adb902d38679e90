"""The presets written out in full (auvjax/presets.py) keep the relations they were once derived by: each named
difference is the only one."""
from auvjax.presets import PRESETS, SCENARIOS, preset_config
from auvjax.scenarios import with_scenario


def _differences(a: str, b: str) -> dict:
    """The fields where presets a and b differ: name -> (a's value, b's value)."""
    keys = PRESETS[a].keys() | PRESETS[b].keys()
    return {k: (PRESETS[a].get(k), PRESETS[b].get(k)) for k in keys if PRESETS[a].get(k) != PRESETS[b].get(k)}


def test_paper_is_paper_td3_with_the_four_choices_made_on_validation():
    """Catches a value of paper-td3 (the preset of the Table 1, smoothness and robustness studies) edited in one of
    the two and not the other."""
    assert _differences("paper", "paper-td3") == {"batch_size": (128, None), "xi": (0.02, None),
                                                  "actor_q": ("min", None), "actor_lr": (3e-4, None)}
    assert _differences("paper-state", "paper-td3") == {"observation": (None, "extended")}


def test_realistic_is_paper_td3_trained_in_the_realistic_scenario():
    """Catches the realistic preset's training drifting from paper-td3's, or its scenario from the rollout CLI's
    `--scenario realistic`."""
    cfg = preset_config("realistic")
    assert cfg == with_scenario(preset_config("paper-td3"), "realistic").replace(threefry="rolled")
    assert set(_differences("realistic", "paper-td3")) == set(SCENARIOS["realistic"]) | {"threefry"}
