"""experiments/control_rate_split.py: the rate of tau split into the compensator and the nominal law's terms."""
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from auvjax.evaluation import eval_sim
from auvjax.plant import nominal_params
from auvjax.rollout import make_rollout
from auvjax.streams import stream_key
from auvjax.train import preset_config

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import control_rate_split  # noqa: E402


def test_rate_is_the_mean_absolute_change_per_second():
    """Fails if the rate forgets the sample time, sums instead of averaging, or drops the absolute value."""
    dt, steps = 0.1, 11
    t = dt * np.arange(steps)
    ramp = np.stack([2.0 * t, -3.0 * t, np.where(np.arange(steps) % 2, 1.0, 0.0)], axis=1)[:, :, None]
    np.testing.assert_allclose(control_rate_split.rate(np.repeat(ramp, 4, axis=2), dt), [2.0, 3.0, 10.0])


@pytest.fixture(scope="module")
def nominal_trace():
    """One batch of recorded rollouts of L (no compensator) on the tiny preset's evaluation simulation."""
    cfg = preset_config("tiny")
    sim = eval_sim(cfg.env, 3.0)
    _, _, trace = make_rollout(sim, 5, trajectory=True)(stream_key(3, "validation"))
    return jax.device_get(trace), sim


def test_split_of_the_nominal_law(nominal_trace):
    """Fails if the Munk moment's sign or its mass indices are wrong, if damping loses |nu|, if the compensator's
    part is read from the wrong field, or if the split counts a diverged rollout."""
    trace, sim = nominal_trace
    model = nominal_params(sim.plant, np.float32)
    terms = control_rate_split.nominal_terms(model, np.asarray(trace.nu))
    u, v, r = (np.asarray(trace.nu, np.float64)[:, i] for i in range(3))
    mass, lin, quad = (np.asarray(x, np.float64) for x in (model.mass, model.damp_lin, model.damp_quad))
    np.testing.assert_allclose(terms["coriolis"][:, 2], (mass[1] - mass[0]) * u * v, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(terms["coriolis"][:, 0], -mass[1] * v * r, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(terms["damping"][:, 1], (lin[1] + quad[1] * np.abs(v)) * v, rtol=1e-5, atol=1e-6)
    res = control_rate_split.split(trace, sim.dt, model)
    assert res["n"] == int((~np.asarray(trace.diverged[-1])).sum()) > 0
    assert all(v == 0.0 for v in res["compensator"].values())  # L has no compensator
    assert all(res["nominal"][a] > 0 for a in res["nominal"])
    for a in res["nominal"]:  # the triangle inequality over the linear split
        assert res["nominal"][a] <= sum(res["nominal_terms"][k][a] for k in control_rate_split.TERMS) * (1 + 1e-9)
    diverged = trace.replace(diverged=np.asarray(trace.diverged).copy())
    diverged.diverged[:, 0] = True
    assert control_rate_split.split(diverged, sim.dt, model)["n"] == res["n"] - 1


@pytest.mark.parametrize("checkpoint", [None, b"not a checkpoint"], ids=["missing", "corrupt"])
def test_a_bad_run_folder_is_one_line_and_exit_2(tmp_path, checkpoint):
    """Fails if a run folder without a checkpoint, or with a corrupt one, ends in a traceback instead of one line
    naming --run and exit code 2."""
    if checkpoint is not None:
        (tmp_path / "checkpoint.msgpack").write_bytes(checkpoint)
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "control_rate_split.py"), "--run",
                           str(tmp_path), "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--run" in lines[0], proc.stderr
