"""Rollouts: vmapped batch == one-by-one loop, per-rollout draws, divergence handling, metrics, the CLI."""
import functools
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import closed_loop as cl
from auvjax import rollout, sharding
from auvjax.metrics import PER_AXIS
from auvjax.plant import true_params
from auvjax.stats import summarize

ROOT = Path(__file__).resolve().parents[1]
ON_REF = cl.SimConfig(start="on-reference", horizon=3.0, steady_t0=1.0)


def _single_loop(cfg):
    """One rollout stepped with closed_loop.measure/advance exactly as a rollout's step keys prescribe."""
    stochastic = rollout.is_stochastic(cfg)

    def run(scen, state, step_key):
        def body(state, k):
            t = k.astype(cfg.jdtype) * cfg.dt
            key = jax.random.fold_in(step_key, k) if stochastic else step_key
            meas = cl.measure(cfg, scen, state, t)
            nxt = cl.advance(cfg, scen, state, meas, jnp.zeros_like(meas.nu), key)
            return nxt, (meas.eta, meas.nu, meas.trk.e, meas.tau_nominal, nxt.diverged)
        return jax.lax.scan(body, state, jnp.arange(cfg.num_steps))[1]

    return run


# jitted once per (config, N): eager draw_batch compiles every primitive on first use and is slow
draw_batch = jax.jit(rollout.draw_batch, static_argnums=(1, 2))


def test_vmapped_batch_equals_one_by_one():
    # the stochastic disturbances exercise the per-rollout, per-step keys as well
    cfg = ON_REF.replace(disturbance=ON_REF.disturbance.replace(disturbance="paper+noise+current"))
    n = 8
    batch, single = rollout.make_rollout(cfg, n, trajectory=True), _single_loop(cfg)

    @jax.jit
    def both(key):
        scen, state, step_keys = rollout.draw_batch(key, cfg, n)
        scen = scen.replace(t0=jnp.full((n,), scen.t0))  # the batch shares one start time; give each its own copy
        to_front = lambda tree: jax.tree.map(lambda a: jnp.moveaxis(a, -1, 0), tree)
        # lax.map runs the rollouts one after another (a loop, not a vmap)
        one_by_one = jax.lax.map(lambda a: single(*a), (to_front(scen), to_front(state), step_keys))
        return batch(key), one_by_one

    (per, diverged, trace), one_by_one = jax.device_get(both(jax.random.key(11)))
    assert trace.eta.shape == (cfg.num_steps, 3, n)
    for i in range(n):
        eta, nu, e, tau, div = (a[i] for a in one_by_one)
        np.testing.assert_allclose(trace.eta[..., i], eta, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(trace.nu[..., i], nu, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(trace.tau_nominal[..., i], tau, rtol=1e-4, atol=1e-2)
        np.testing.assert_allclose(per["mse"][:, i], np.mean(e * e, axis=0), rtol=1e-4, atol=1e-9)
        assert bool(diverged[i]) == bool(div[-1])
    # the rollouts really are different from one another
    assert np.min(np.abs(np.diff(per["mse"][0]))) > 0


def test_model_error_draws_per_rollout_and_reproducible():
    cfg = ON_REF.replace(plant=ON_REF.plant.replace(eps_mass=0.2, eps_damp=0.3))
    scen_a, scen_b, scen_c = (draw_batch(jax.random.key(s), cfg, 16)[0] for s in (5, 5, 6))
    for name, eps in (("mass", 0.2), ("damp_lin", 0.3), ("damp_quad", 0.3)):
        a, b, c = (np.asarray(getattr(s.plant, name)) for s in (scen_a, scen_b, scen_c))
        assert a.shape == (3, 16)
        np.testing.assert_array_equal(a, b)  # same seed, same plants
        assert not np.allclose(a, c)  # another seed, other plants
        for row in a:  # every rollout draws its own coefficients
            assert len(np.unique(row)) == 16
        ratio = a / np.asarray(getattr(cfg.plant, name), np.float32)[:, None]
        assert np.all(ratio >= 1 - eps - 1e-6) and np.all(ratio <= 1 + eps + 1e-6)
        # uniform in (-eps, eps): both signs occur
        assert np.any(ratio < 1 - eps / 3) and np.any(ratio > 1 + eps / 3)
        # each coefficient draws its own delta (axes differ)
        assert not np.allclose(ratio[0], ratio[1]) and not np.allclose(ratio[1], ratio[2])
    # ... and linear and quadratic damping are independent
    rel = lambda name: np.asarray(getattr(scen_a.plant, name)) / np.asarray(getattr(cfg.plant, name))[:, None]
    assert not np.allclose(rel("damp_lin"), rel("damp_quad"))


@pytest.mark.parametrize("mode,sign", [("plus", 1.0), ("minus", -1.0)])
def test_signed_corners_are_exact(mode, sign):
    plant_cfg = ON_REF.plant.replace(error_mode=mode, eps_mass=0.1, eps_damp=0.25)
    for seed in (0, 1):
        params = true_params(jax.random.key(seed), plant_cfg)
        for name, eps in (("mass", 0.1), ("damp_lin", 0.25), ("damp_quad", 0.25)):
            nominal = np.asarray(getattr(plant_cfg, name), np.float32)
            want = nominal * (np.float32(1) + np.float32(sign * eps))
            np.testing.assert_allclose(np.asarray(getattr(params, name)), want, rtol=1e-6)


def _no_nan(obj):
    """True if a nested dict/list holds only finite floats, ints or None."""
    if isinstance(obj, dict):
        return all(_no_nan(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return all(_no_nan(v) for v in obj)
    if isinstance(obj, float):
        return math.isfinite(obj)
    return obj is None or isinstance(obj, (int, str, bool))


@functools.cache
def _unstable_runs():
    """Two unstable cases: +-90 % mass error (a mix), and the origin start at dt = 0.1."""
    mixed = ON_REF.replace(horizon=20.0, steady_t0=10.0, plant=ON_REF.plant.replace(eps_mass=0.9))
    origin = cl.SimConfig(start="origin", horizon=8.0, steady_t0=4.0)
    runs = rollout.make_rollout(mixed, 16, trajectory=True), rollout.make_rollout(origin, 4)
    return jax.device_get([r(jax.random.key(1)) for r in runs])  # each run's executable kept between processes


def test_unstable_rollouts_flagged_frozen_and_excluded():
    # a +-90 % mass error makes some loops unstable (through the Munk moment)
    per, diverged, trace = _unstable_runs()[0]
    assert 0 < diverged.sum() < 16, "need a mix of stable and diverged rollouts"
    for v in per.values():
        assert np.all(np.isfinite(v))
    assert np.all(np.isfinite(trace.eta)) and np.all(np.isfinite(trace.nu))
    # the flag is sticky and the state is frozen from the step it went bad
    for i in np.flatnonzero(diverged):
        flags = trace.diverged[:, i]
        first = int(np.argmax(flags))
        assert flags[first:].all() and not flags[:first].any()
        assert np.all(trace.eta[first + 1:, :, i] == trace.eta[first + 1, :, i])
    summary = summarize(per, diverged)
    assert summary["diverged"] == int(diverged.sum()) and summary["num_rollouts"] == 16
    assert _no_nan(summary)
    json.dumps(summary, allow_nan=False)
    ok = ~diverged
    for i, a in enumerate(("x", "y", "psi")):
        assert summary["mse"][a] == pytest.approx(float(np.mean(per["mse"][i, ok].astype(np.float64))), rel=1e-6)
        assert summary["mse_steady"][a] == pytest.approx(float(np.mean(per["mse_steady"][i, ok])), rel=1e-5)
    # when every rollout diverged, every mean is None (never NaN)
    gone = summarize(jax.tree.map(lambda v: v[..., diverged], per), diverged[diverged])
    assert gone["diverged"] == gone["num_rollouts"] == int(diverged.sum())
    assert all(gone[k][a] is None for k in ("mse", "mse_ci95", "mse_steady") for a in ("x", "y", "psi"))
    assert gone["energy"] is None and _no_nan(gone)
    json.dumps(gone, allow_nan=False)


def test_origin_start_at_dt_01_diverges():
    per, diverged, _ = _unstable_runs()[1]  # the paper's origin start at dt = 0.1 asks for ~20 m/s
    assert diverged.all()
    for v in per.values():
        assert np.all(np.isfinite(v))
    summary = summarize(per, diverged)
    assert summary["mse"]["x"] is None and summary["diverged"] == 4 and _no_nan(summary)


def test_summarize_ci_matches_hand_computation():
    rng = np.random.default_rng(0)
    n = 9
    per = {k: rng.lognormal(size=(3, n)) for k in PER_AXIS}
    per.update(energy=rng.lognormal(size=n), sat_frac=rng.uniform(size=n), outcome=np.zeros(n, np.int32))
    per["mse"][:, 2] = np.nan  # a diverged rollout's values never enter a mean, whatever they are
    diverged = np.zeros(n, bool)
    diverged[[2, 5]] = True
    s = summarize(per, diverged)
    ok = ~diverged
    k = int(ok.sum())
    assert k == 7
    tq = 2.4469118511449786  # scipy.stats.t.ppf(0.975, 6); summarize's quantile is exact
    for i, a in enumerate(("x", "y", "psi")):
        v = per["mse"][i, ok]
        assert s["mse"][a] == pytest.approx(v.mean(), rel=1e-12)
        assert s["mse_ci95"][a] == pytest.approx(tq * v.std(ddof=1) / math.sqrt(k), rel=1e-9)
    v = per["energy"][ok]
    assert s["energy"] == pytest.approx(v.mean(), rel=1e-12)
    assert s["energy_ci95"] == pytest.approx(tq * v.std(ddof=1) / math.sqrt(k), rel=1e-9)
    assert s["diverged"] == 2 and s["num_rollouts"] == n
    # one survivor: a mean, no CI
    one = summarize(per, np.arange(n) != 0)
    assert one["mse"]["x"] == pytest.approx(per["mse"][0, 0]) and one["mse_ci95"]["x"] is None


def test_stochastic_disturbances_vary_by_seed_and_reproduce():
    exact = ON_REF.plant.replace(eps_mass=0.0, eps_damp=0.0)  # only the disturbance can be random
    runs = {c: rollout.make_rollout(ON_REF.replace(plant=exact, disturbance=ON_REF.disturbance.replace(disturbance=c)),
                                    4) for c in ("noise", "current", "paper")}
    run = lambda k: {c: r(k)[0]["mse"] for c, r in runs.items()}  # each run's executable kept between processes
    a, b, c = (jax.device_get(run(jax.random.key(s))) for s in (0, 0, 1))
    for comp in ("noise", "current"):
        np.testing.assert_array_equal(a[comp], b[comp])  # same seed: the same rollouts
        assert not np.allclose(a[comp], c[comp], rtol=1e-3, atol=0), comp  # another seed: others
        assert np.min(np.abs(np.diff(a[comp][0]))) > 0, comp  # and they differ within a batch
    # the paper's d(t) is deterministic: with an exact model every seed and every rollout is the same
    np.testing.assert_allclose(a["paper"], c["paper"], rtol=1e-6)
    np.testing.assert_allclose(a["paper"][:, 0], a["paper"][:, 1], rtol=1e-6)


def _cli(args, cwd):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-m", "auvjax.rollout", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


BAD_FLAGS = (("--horizon", "-1"), ("--num-rollouts", "2.5"), ("--controller", "foo"),
             ("--disturbance", "paper+bogus"))


@pytest.mark.parametrize("flag,value", BAD_FLAGS)
def test_cli_bad_flag_one_line_exit_2(flag, value, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        rollout.main([flag, value, "--out", str(tmp_path / "bad")])
    assert exc.value.code == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and flag in lines[0], captured.err
    assert not (tmp_path / "bad").exists()


@pytest.mark.slow
def test_cli_writes_metrics_and_plot(tmp_path):
    good = _cli(["--horizon", "2", "--num-rollouts", "4", "--out", "tmp"], tmp_path)
    # one bad flag through a real process too: nothing else (warnings, tracebacks) reaches stderr
    bad = {flag: _cli([flag, value, "--out", "bad"], tmp_path) for flag, value in BAD_FLAGS[3:]}
    for flag, proc in bad.items():
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 2, (flag, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1, (flag, err)
        assert flag in lines[0], (flag, err)
    assert not (tmp_path / "bad").exists()
    out, err = good.communicate(timeout=240)
    assert good.returncode == 0, err
    text = (tmp_path / "tmp" / "metrics.json").read_text()
    metrics = json.loads(text)
    for key in ("mse", "mse_steady", "diverged", "config"):
        assert key in metrics
    assert _no_nan({k: v for k, v in metrics.items() if k != "config"})
    assert set(metrics["mse"]) == {"x", "y", "psi"}
    assert metrics["num_rollouts"] == 4 and 0 <= metrics["diverged"] <= 4
    assert metrics["config"]["horizon"] == 2.0
    # no --devices: the host's cores, reduced to the largest count that divides the 4 rollouts
    assert metrics["devices"] == sharding.largest_divisor(4, sharding.host_cores())
    png = (tmp_path / "tmp" / "trajectory.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 1000
    # strict JSON: no Infinity/NaN tokens (the config's tau_max = inf is written as the string "inf")
    json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    assert metrics["config"]["plant"]["tau_max"] == ["inf", "inf", "inf"]


@pytest.mark.slow
def test_cli_split_over_two_devices_gives_the_same_results(tmp_path):
    # stochastic disturbances (per-rollout keys) and model error, on one device and split over two CPU devices
    common = ["--horizon", "3", "--steady-t0", "1", "--num-rollouts", "8", "--disturbance", "paper+noise+current",
              "--model-error", "0.3"]
    procs = {d: _cli([*common, "--devices", str(d), "--out", f"d{d}"], tmp_path) for d in (1, 2)}
    odd = _cli([*common, "--num-rollouts", "7", "--devices", "2", "--out", "odd"], tmp_path)
    results = {}
    for d, proc in procs.items():
        _, err = proc.communicate(timeout=240)
        assert proc.returncode == 0, err
        results[d] = json.loads((tmp_path / f"d{d}" / "metrics.json").read_text())
    # the outputs really were laid out over two devices
    assert results[2].pop("devices") == 2 and results[1].pop("devices") == 1
    # the same rollouts: every metric to float32 rounding (XLA may compile a device's block differently; `bench sim`
    # reports whether the bits are equal), the same diverged count
    assert results[1]["diverged"] == results[2]["diverged"] and results[1]["num_rollouts"] == 8
    for name in ("mse", "mse_steady", "iae", "max_err"):
        for axis in ("x", "y", "psi"):
            assert results[2][name][axis] == pytest.approx(results[1][name][axis], rel=1e-5), (name, axis)
    assert results[2]["energy"] == pytest.approx(results[1]["energy"], rel=1e-5)
    _, err = odd.communicate(timeout=120)  # an explicit --devices that does not divide is refused, not adapted
    assert odd.returncode == 2 and len(err.strip().splitlines()) == 1, err
    assert "argument --devices: must divide --num-rollouts (7); allowed: 1, 7; got 2" in err, err
    assert not (tmp_path / "odd").exists()


def test_the_steady_window_starts_at_steady_t0_in_seconds_for_any_dt():
    """mse_steady is the mean squared error over the samples at t >= steady_t0 = 30 s of a 40 s rollout, whatever
    the sample time: 100 samples at dt 0.1, 200 at dt 0.05. Catches a window counted in samples (k >= 30: from 3 s
    at dt 0.1) or ending where it should start."""
    for dt in (0.1, 0.05):
        cfg = cl.SimConfig(start="on-reference", horizon=40.0, steady_t0=30.0, dt=dt)
        per, _, trace = jax.device_get(rollout.make_rollout(cfg, 2, trajectory=True)(jax.random.key(3)))
        window = trace.t[:, 0] >= 30.0 - 1e-4
        assert abs(int(window.sum()) - round(10.0 / dt)) <= 1 and window[-1] and not window[0]
        np.testing.assert_allclose(per["mse_steady"], np.mean(trace.e[window] ** 2, axis=0), rtol=1e-4)


def test_a_compensator_without_a_cache_key_is_never_cached(cache):
    """Rollouts with a compensator and the `cache_key` naming it go through the executable cache; two compensators
    that nothing names are each traced, never served from it (catches a cache keyed on the config alone, which
    would fly the first compensator's program for the second: its entry's key is the same)."""
    cfg, key = ON_REF.replace(horizon=1.0), jax.random.key(2)
    push = lambda force: (lambda meas: jnp.full_like(meas.nu, force))
    pushed = [rollout.make_rollout(cfg, 2, compensator=push(f))(key)[0]["mse"] for f in (50.0, -50.0)]
    assert not list(cache.glob("*.pkl"))
    named = [rollout.make_rollout(cfg, 2, compensator=push(f), cache_key=f)(key)[0]["mse"] for f in (50.0, -50.0)]
    assert len(list(cache.glob("*.pkl"))) == 2
    for got in (pushed, named):
        assert np.all(np.asarray(got[0]) != np.asarray(got[1]))
