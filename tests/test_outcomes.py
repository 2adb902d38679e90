"""Outcomes, robust and paired statistics, exact t quantiles and the three key streams."""
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import closed_loop as cl
from auvjax import outcomes, rollout, stats
from auvjax.metrics import PER_AXIS
from auvjax.programs import cached_jit
from auvjax.streams import STREAMS, stream_key

EXACT = cl.SimConfig(horizon=40.0, steady_t0=20.0)
EXACT = EXACT.replace(plant=EXACT.plant.replace(eps_mass=0.0, eps_damp=0.0))


def _yaw(meas, torque):
    """A compensator adding a constant yaw moment (to construct each outcome)."""
    return jnp.stack([0.0 * torque, 0.0 * torque, torque]).astype(meas.nu.dtype)


def _constructed_runs(key):
    """Per-rollout metrics of rollouts built to land in each outcome."""
    no_integral = EXACT.replace(controller=EXACT.controller.replace(k2=(0.01, 0.01, 0.0)))
    fast_bound = no_integral.replace(r_max=50.0)
    # a Gerono lemniscate: its psi_d = atan2(...) wraps at +-pi twice in 100 s, which the exact loop tracks
    lemniscate = EXACT.replace(horizon=100.0, reference=EXACT.reference.replace(reference="lemniscate", omega=0.05),
                               disturbance=EXACT.disturbance.replace(disturbance="none"))
    push = rollout.make_rollout(no_integral, 1, compensator=_yaw)
    spin = rollout.make_rollout(fast_bound, 1, compensator=_yaw)
    return {"tracked": push(key, 0.0)[:2], "offset": push(key, 20.0)[:2], "spin_fast_bound": spin(key, 100.0)[:2],
            "spin": push(key, 100.0)[:2], "lemniscate": rollout.make_rollout(lemniscate, 1, trajectory=True)(key)}


@pytest.fixture(scope="module")
def constructed():
    """`_constructed_runs` in one program (loaded in a later run)."""
    return jax.device_get(cached_jit(_constructed_runs)(jax.random.key(0)))


def test_each_outcome_from_a_constructed_rollout(constructed):
    code = {name: int(r[0]["outcome"][0]) for name, r in constructed.items()}
    # no compensation: the exact model tracks the paper's circle
    assert code["tracked"] == outcomes.TRACKED
    # a constant 20 N m yaw moment against the loop's 28.7 N m/rad (no heading integral): a settled offset
    per = constructed["offset"][0]
    assert code["offset"] == outcomes.HEADING_LOST
    assert per["heading_slip"][0] < math.pi and per["rmse_steady"][2, 0] > EXACT.heading_rms_max
    # 100 N m spins the vehicle: with a loose yaw-rate bound it slips turn after turn (heading_lost) ...
    per = constructed["spin_fast_bound"][0]
    assert code["spin_fast_bound"] == outcomes.HEADING_LOST and per["heading_slip"][0] > 4 * math.pi
    assert not constructed["spin_fast_bound"][1][0]
    # ... and with the default physical bound r_max = 2 rad/s it is diverged (the bound is applied)
    assert code["spin"] == outcomes.DIVERGED and constructed["spin"][1][0]


def test_heading_slip_unwraps_a_wrapped_reference(constructed):
    per, diverged, trace = constructed["lemniscate"]
    jumps = np.abs(np.diff(trace.eta_d[:, 2, 0]))
    assert np.sum(jumps > math.pi) >= 2  # psi_d itself wraps
    raw = np.abs(trace.eta[:, 2, 0] - trace.eta_d[:, 2, 0]).max()
    assert raw > 6.0  # eta - eta_d, not unwrapped, would read as a slip of a full turn
    assert per["heading_slip"][0] < 0.05 and int(per["outcome"][0]) == outcomes.TRACKED and not diverged[0]


def _synthetic(n=8, seed=0):
    rng = np.random.default_rng(seed)
    per = {k: rng.lognormal(size=(3, n)) for k in PER_AXIS}
    per.update(energy=rng.lognormal(size=n), sat_frac=rng.uniform(size=n), heading_slip=rng.uniform(size=n),
               outcome=np.zeros(n, np.int32))
    return per


def test_summarize_counts_outcomes_and_gives_tracked_only_and_robust_statistics():
    per = _synthetic(8)
    per["outcome"][[1, 2]] = outcomes.HEADING_LOST
    per["outcome"][5] = outcomes.DIVERGED
    diverged = per["outcome"] == outcomes.DIVERGED
    s = stats.summarize(per, diverged)
    assert s["outcomes"] == {"tracked": 5, "heading_lost": 2, "diverged": 1}
    ok, tracked = ~diverged, per["outcome"] == outcomes.TRACKED
    for i, a in enumerate(("x", "y", "psi")):
        assert s["mse"][a] == pytest.approx(per["mse"][i, ok].mean(), rel=1e-12)
        assert s["tracked"]["mse"][a] == pytest.approx(per["mse"][i, tracked].mean(), rel=1e-12)
        q25, med, q75 = np.quantile(per["mse"][i, ok], (0.25, 0.5, 0.75))
        assert (s["mse_q25"][a], s["mse_median"][a], s["mse_q75"][a]) == pytest.approx((q25, med, q75), rel=1e-12)
        assert s["tracked"]["mse_steady_median"][a] == pytest.approx(np.median(per["mse_steady"][i, tracked]))
    assert s["tracked"]["n"] == 5 and s["num_rollouts"] == 8
    json.dumps(s, allow_nan=False)


def test_pairing_drops_a_scenario_diverged_under_either_for_both():
    n = 8
    base, other = _synthetic(n, 1), _synthetic(n, 2)
    base["mse"][:, 3] = 1e6  # L diverged here (its frozen value is huge) ...
    other["mse"][:, 6] = 1e-9  # ... and LRL here
    div_b, div_o = np.arange(n) == 3, np.arange(n) == 6
    base["outcome"][3] = other["outcome"][6] = outcomes.DIVERGED
    pair = stats.paired({"L": (base, div_b), "LRL": (other, div_o)}, base="L")
    keep = ~(div_b | div_o)
    assert pair["n"] == 6 and pair["excluded"] == 2
    for name, per in (("L", base), ("LRL", other)):
        summary = pair["summaries"][name]
        assert summary["num_rollouts"] == 6 and summary["outcomes"]["diverged"] == 0
        assert summary["mse"]["x"] == pytest.approx(per["mse"][0, keep].mean(), rel=1e-12)
    vs = pair["vs_base"]["LRL"]
    ratios = other["mse"][:, keep] / base["mse"][:, keep]
    for i, a in enumerate(("x", "y", "psi")):
        assert vs["ratio"]["median"][a] == pytest.approx(np.median(ratios[i]), rel=1e-12)
        assert vs["reduction_median"][a] == pytest.approx(1 - np.median(ratios[i]), rel=1e-12)
        assert vs["reduction_of_means"][a] == pytest.approx(
            1 - other["mse"][i, keep].mean() / base["mse"][i, keep].mean(), rel=1e-12)
        # the median of ratios is not the ratio of medians (a classic slip)
        assert not np.isclose(np.median(ratios[i]), np.median(other["mse"][i, keep]) / np.median(base["mse"][i, keep]))
    steady = other["mse_steady"][:, keep] / base["mse_steady"][:, keep]
    assert vs["steady"]["ratio"]["q75"]["y"] == pytest.approx(np.quantile(steady[1], 0.75), rel=1e-12)


@pytest.mark.parametrize("dof,value", [(1, 12.706204736174705), (2, 4.302652729749464), (5, 2.570581835636314),
                                       (30, 2.042272456301238)])
def test_t_quantile_matches_tables(dof, value):
    assert stats.student_t_quantile(0.975, dof) == pytest.approx(value, rel=1e-9)
    assert stats.student_t_quantile(0.025, dof) == pytest.approx(-value, rel=1e-9)
    assert stats.student_t_cdf(value, dof) == pytest.approx(0.975, abs=1e-12)


def test_mean_ci_uses_the_exact_t_quantile():
    values = np.asarray([1.0, 2.0])  # 1 degree of freedom: the quantile is 12.7, not ~9.7
    mean, ci = stats.mean_ci(values)
    assert mean == 1.5 and ci == pytest.approx(12.706204736174705 * np.std(values, ddof=1) / math.sqrt(2), rel=1e-9)


def test_the_three_streams_never_share_a_key():
    seeds = range(200)
    data = {(s, name): tuple(np.asarray(jax.random.key_data(stream_key(s, name))).tolist())
            for s in seeds for name in STREAMS}
    assert len(set(data.values())) == len(data)
    raw = {tuple(np.asarray(jax.random.key_data(jax.random.key(s))).tolist()) for s in seeds}
    assert raw.isdisjoint(data.values())  # no stream is the bare seed's key either
    # and the scenarios they draw differ: rollout keys of validation and test never coincide
    per_rollout = lambda k: {tuple(r) for r in np.asarray(jax.random.key_data(jax.random.split(k, (64, 2))[:, 0]))}
    assert per_rollout(stream_key(0, "validation")).isdisjoint(per_rollout(stream_key(0, "test")))
    with pytest.raises(ValueError, match="stream must be one of"):
        stream_key(0, "eval")


def test_each_threshold_is_compared_with_its_own_quantity():
    """Values between the thresholds (heading_slip_max pi, heading_rms_max 0.3; nu_max 20 m/s, r_max 2 rad/s,
    err_max 500 m) tell each one from the others: a 1 rad slip is under pi (tracked) though over 0.3, an RMS of
    0.5 rad over 0.3 (heading_lost) though under pi; the x axis' RMS does not count; 15 m/s surge is under nu_max
    though over r_max; a 100 m error under err_max though over nu_max. Catches each comparison made with another
    threshold or another quantity."""
    cfg = cl.SimConfig()
    per = {"heading_slip": jnp.asarray([1.0, 3.5, 0.1, 0.1, 0.1]),
           "rmse_steady": jnp.asarray([[0.5, 0.5, 0.1, 0.5, 0.5], [0.0] * 5, [0.1, 0.1, 0.5, jnp.nan, 0.1]])}
    code = outcomes.classify(per, jnp.asarray([False, False, False, False, True]), cfg)
    assert [outcomes.OUTCOMES[c] for c in np.asarray(code)] == ["tracked", "heading_lost", "heading_lost",
                                                               "tracked", "diverged"]
    cases = {"surge 15 m/s": ([15.0, 0, 0], [0, 0], False), "sway 25 m/s": ([0, 25.0, 0], [0, 0], True),
             "yaw rate 1.5 rad/s": ([0, 0, 1.5], [0, 0], False), "yaw rate 2.5 rad/s": ([0, 0, 2.5], [0, 0], True),
             "error 100 m": ([0, 0, 0], [60.0, 80.0], False), "error 600 m": ([0, 0, 0], [0, 600.0], True)}
    nu = jnp.asarray([c[0] for c in cases.values()], jnp.float32).T
    e = jnp.asarray([c[1] + [0.0] for c in cases.values()], jnp.float32).T
    plant = cl.PlantState(jnp.zeros_like(nu), nu, jnp.zeros_like(nu))
    bad = dict(zip(cases, np.asarray(cl.is_bad(cfg, plant, e)).tolist()))
    assert bad == {name: c[2] for name, c in cases.items()}
