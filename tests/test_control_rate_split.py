"""experiments/control_rate_split.py: the rate of tau split into the compensator and the nominal law's terms."""
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax.evaluation import eval_sim, oracle_sim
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


@pytest.mark.slow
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


def test_needed_correction_is_the_disturbance_without_model_error():
    """With the true model equal to the nominal one, the correction from the nominal law to the oracle is -d at the
    sample's midpoint, exactly what the oracle feeds forward. Fails if the sign is flipped, if the nominal law is
    evaluated a sample late, if the oracle's law stands in for the nominal one, or if the model error is ignored
    (the second half: with model error the correction is no longer -d). (The integral z is not checked: without
    model error both laws carry the same z terms, which cancel.)"""
    cfg = preset_config("tiny")
    sim = eval_sim(cfg.env, 3.0).replace(plant=cfg.env.sim.plant.replace(eps_mass=0.0, eps_damp=0.0))
    key, n = stream_key(4, "validation"), 3
    _, _, oracle = make_rollout(oracle_sim(sim), n, trajectory=True)(key)
    correction = control_rate_split.needed_correction(sim, key, n, jax.device_get(oracle))
    t = np.asarray(oracle.t[:, 0], np.float64) + 0.5 * sim.dt
    d = np.stack([200 * np.sin(t), 600 * np.cos(t), 10 * np.sin(t) + 10 * np.cos(t)], axis=1)[:, :, None]
    np.testing.assert_allclose(correction, -np.broadcast_to(d, correction.shape), atol=2e-3 * 600)
    erred = sim.replace(plant=cfg.env.sim.plant)  # the tiny preset's model error (10% mass, 25% damping)
    _, _, oracle = make_rollout(oracle_sim(erred), n, trajectory=True)(key)
    correction = control_rate_split.needed_correction(erred, key, n, jax.device_get(oracle))
    assert np.abs(correction + d).max() > 10.0


def test_needed_summary_counts_the_samples_over_the_scale():
    """Fails if the share is taken against the scale instead of SATURATED_ACTION x scale, over the wrong axis, or
    counts a rollout that is not kept."""
    c = np.zeros((10, 3, 3))
    c[:2, 1, 0] = -0.995 * 800  # rollout 0: 2 of 10 samples past 0.99 x 800 N in y
    c[:, 1, 1] = 0.98 * 800  # rollout 1: under the threshold
    c[:, 0, 2] = 1e4  # rollout 2: not kept
    res = control_rate_split.needed_summary(c, np.array([True, True, False]), (300.0, 800.0, 40.0))
    assert res["n"] == 2
    assert res["share_over_scale"] == {"x": 0.0, "y": 0.1, "psi": 0.0}
    assert res["peak_max"]["y"] == 0.995 * 800 and res["peak_max"]["x"] == 0.0


def test_band_shares_put_a_tone_in_its_band_in_rad_per_s():
    """Fails if the bands are read in Hz instead of rad/s (5 rad/s is 0.8 Hz: it would land in the 0.8-1.2 band),
    if the shares are not normalised per axis, or if the rollout axis is mixed into the frequency axis."""
    dt, steps = 0.1, 2000
    t = dt * np.arange(steps)[:, None, None]
    x = np.concatenate([np.sin(1.0 * t), np.sin(5.0 * t), 3.0 * np.sin(9.0 * t)], axis=1)  # (steps, 3, 1)
    x = np.repeat(x, 2, axis=2) * np.array([1.0, 2.0])  # two rollouts, one twice the other
    shares = control_rate_split.band_shares(x, dt)
    np.testing.assert_allclose(shares.sum(axis=1), 1.0)
    for axis, band in enumerate((1, 3, 4)):  # 0.8-1.2, 3-6 and 6-12 rad/s
        assert shares[axis, band] > 0.95, shares[axis]


def test_velocity_jacobians_are_exact_and_the_rebuild_matches_the_flight():
    """With a linear compensator K nu, its Jacobian is K itself: fails if rows and columns are swapped or a rollout
    is read as another's; the nominal law's d N / d u is the Munk moment's (M_y - M_x) v at every sample: fails
    for a wrong sign or mass index or a derivative through the wrong input; and the compensation rebuilt from the
    recorded states is the one flown: fails if the previous compensation, the integral z or the time are rebuilt
    wrong (the compensator below reads all three)."""
    cfg = preset_config("tiny")
    sim = eval_sim(cfg.env, 3.0)
    key, n = stream_key(5, "validation"), 3
    gain = np.array([[-4.0, 0.3, 0.7], [0.1, -9.0, -0.2], [0.05, 0.4, -0.6]], np.float32)

    def linear(meas):
        extra = 0.3 * meas.tau_extra_prev + 5.0 * meas.z + 2.0 * jnp.sin(meas.t) + meas.trk.e
        return jnp.asarray(gain) @ meas.nu + extra

    # the key names the compensator (its gains are this file's code): the program loads in a later run
    _, _, trace = make_rollout(sim, n, trajectory=True, compensator=linear, cache_key="linear")(key)
    trace = jax.device_get(trace)
    assert not np.asarray(trace.diverged).any()  # a frozen rollout's recorded state is not the one it flew from
    rebuilt, comp, law = control_rate_split.velocity_jacobians(sim, key, n, trace, linear)
    np.testing.assert_allclose(comp, np.broadcast_to(gain[None, :, :, None], comp.shape), rtol=1e-5, atol=1e-4)
    mass = np.asarray(nominal_params(sim.plant, np.float32).mass, np.float64)
    v = np.asarray(trace.nu, np.float64)[:, 1]
    np.testing.assert_allclose(law[:, 2, 0], (mass[1] - mass[0]) * v, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(rebuilt, trace.tau_extra, rtol=1e-5, atol=1e-3)
    steady = np.ones(trace.t.shape[0], bool)
    gains = control_rate_split.feedback_gains(sim, key, n, trace, linear, steady)
    assert gains["compensator"]["x"]["r"] == pytest.approx(0.7, rel=1e-5)
    assert gains["rebuild_max_gap"] < 1e-3


def test_the_linearised_loop_is_the_flown_one_and_finds_a_known_mode():
    """The closed-loop step from a recorded state gives the next recorded state (fails if the step is not the
    loop's: the compensation not scaled back, the integral or the time wrong); a compensator that answers its own
    previous output with -0.9 of it has a mode at lambda = -0.9, at the Nyquist rate pi / T, living in that memory
    (fails if the frequency is read in Hz or per step, the modulus or the eigenvector's share misread)."""
    cfg = preset_config("tiny")
    sim = eval_sim(cfg.env, 3.0)
    key, n = stream_key(6, "validation"), 2
    scale = np.asarray(cfg.env.action_scale, np.float32)
    memory = lambda meas: -0.9 * meas.tau_extra_prev + 5.0 * jnp.tanh(meas.trk.e)
    _, _, trace = make_rollout(sim, n, trajectory=True, compensator=memory, cache_key="memory")(key)
    trace = jax.device_get(trace)
    assert not np.asarray(trace.diverged).any()
    scen, state0, z, prev = control_rate_split.recorded_states(sim, key, n, trace)
    take = lambda tree, i: jax.tree.map(lambda x: x[..., i] if x.ndim else x, tree)
    k, i = 12, 1
    step = control_rate_split.closed_loop_step(sim, take(scen, i), take(state0, i), memory, jnp.asarray(scale),
                                               trace.t[k, 0])
    x = jnp.concatenate([trace.eta[k][:, i], trace.nu[k][:, i], z[k][:, i], prev[k][:, i] / scale])
    want = np.concatenate([trace.eta[k + 1][:, i], trace.nu[k + 1][:, i], z[k + 1][:, i],
                           trace.tau_extra[k][:, i] / scale])
    np.testing.assert_allclose(step(x), want, rtol=1e-5, atol=1e-5)
    modes = control_rate_split.oscillatory_modes(sim, key, n, trace, memory, cfg.env.action_scale, [10, 20])
    assert modes["samples"] == 4
    assert modes["modulus"] == pytest.approx(0.9, abs=0.02)
    assert modes["frequency"] == pytest.approx(np.pi / sim.dt, rel=1e-3)
    assert modes["share"]["previous compensation"] > 0.9
