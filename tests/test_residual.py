"""Residual sizing to the base law (auvjax/residual.py) and the observation's new parts."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import env as envlib
from auvjax.closed_loop import SimConfig
from auvjax.config import apply_updates, field_paths
from auvjax.residual import base_levels, size_to_base
from auvjax.train import preset_config


def with_fields(cfg, **values):
    """`cfg` with fields set by name."""
    paths = field_paths(cfg)
    return apply_updates(cfg, {paths[k]: v for k, v in values.items()})


def test_error_force_of_the_nominal_law_on_the_exact_model_is_the_disturbance():
    """On the exact model, M (s_dot + kv s) = d for the nominal law: its 99th percentile is the paper's d(t) amplitude
    in x and y (200, 600 N; |sin| and |cos| of a uniform phase reach 0.9999 at p99) to 1.5% at T = 0.1 s. (In yaw the
    held input's Munk coupling over a sample is of the order of d itself, so yaw has no such known answer.) A missing
    M_hat, a flipped kv term, or a measured instead of true s each miss it by far more."""
    sim = with_fields(SimConfig(horizon=100.0), eps_mass=0.0, eps_damp=0.0)
    levels = base_levels(sim, jax.random.key(0), 4)
    assert levels["force_p99"]["x"] == pytest.approx(200.0, rel=0.015)
    assert levels["force_p99"]["y"] == pytest.approx(600.0, rel=0.015)
    assert levels["diverged"] == 0


def test_size_to_base_sets_the_scale_and_weights_and_turns_the_switches_off():
    """action_scale = c x the base's p99 error force, the observation keeps the former scale for forces, Q_i =
    q_i / the base's median MSE_i, the switches off (so a saved config never sizes twice), the record beside it."""
    cfg = preset_config("tiny")
    cfg = with_fields(cfg, scale_from_base=2.0, reward_from_base=True, controller="dob", q_weight=(1.0, 2.0, 3.0))
    sized, record = size_to_base(cfg, seed=5, num_rollouts=4)
    levels = base_levels(cfg.env.sim.replace(horizon=cfg.eval_horizon), jax.random.key(0), 4)  # another stream
    assert sized.env.scale_from_base == 0.0 and not sized.env.reward_from_base
    np.testing.assert_allclose(sized.env.action_scale, [2.0 * record["force_p99"][a] for a in ("x", "y", "psi")])
    np.testing.assert_allclose(sized.env.q_weight, [q / record["mse_median"][a]
                                                    for q, a in zip((1.0, 2.0, 3.0), ("x", "y", "psi"))])
    assert sized.env.obs_force_scale == cfg.env.action_scale
    assert record["stream"] == "stream_key(5, 'validation')"
    assert levels["force_p99"] != record["force_p99"]  # the record is of the seed's validation stream
    again, none = size_to_base(sized, seed=5, num_rollouts=4)
    assert again is sized and none is None


def test_force_scale_defaults_to_the_action_scale():
    """obs_force_scale 0 on an axis: that axis's forces are over the action scale (the former observation, bit for
    bit); a positive one replaces it."""
    env = envlib.EnvConfig()
    np.testing.assert_array_equal(envlib.force_scale(env, jnp.float32), jnp.asarray(env.action_scale, jnp.float32))
    env = env.replace(obs_force_scale=(10.0, 0.0, 1.0))
    np.testing.assert_array_equal(envlib.force_scale(env, jnp.float32), [10.0, env.action_scale[1], 1.0])


def test_observation_ends_with_the_thrust_estimate():
    """With --estimate-actuator the observation grows by 3 and ends with tau_hat / force scale; the paper's state
    never carries it."""
    cfg = with_fields(preset_config("paper"), estimate_actuator=True, thrust_lag=0.2, controller="dob",
                      obs_force_scale=(100.0, 200.0, 10.0))
    env = cfg.env
    assert envlib.obs_dim(env) == envlib.obs_dim(env.replace(sim=env.sim.replace(estimate_actuator=False))) + 3
    obs, state = envlib.reset(jax.random.key(0), env)
    assert obs.shape == (envlib.obs_dim(env),)
    obs, state, *_ = envlib.step(jax.random.key(1), state, jnp.ones(3), env)
    tau_hat = state.meas.actuator.tau_hat
    assert float(jnp.abs(tau_hat).min()) > 0  # the thrusters have started to deliver
    np.testing.assert_allclose(obs[-3:], tau_hat / jnp.asarray([100.0, 200.0, 10.0]), rtol=1e-6)
    paper = env.replace(observation="paper")
    assert envlib.obs_dim(paper) == 11


def _study():
    """experiments/residual.py as a module."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import residual

    return residual


def test_study_designs_follow_the_scenario():
    """dob always; dob+lead only where the thrusters lag, at their time constant; +kf only with noisy sensors (a lead
    on a lag-free plant, or a filter with nothing to filter, is not the engineer's design)."""
    study = _study()
    from auvjax.scenarios import with_scenario

    paper = study.designs(preset_config("paper").env.sim)
    assert list(paper) == ["dob"]
    realistic = study.designs(with_scenario(preset_config("paper"), "realistic").env.sim)
    assert list(realistic) == ["dob", "dob+lead", "dob+kf", "dob+lead+kf"]
    lead_sim, lead_grid = realistic["dob+lead"]
    assert lead_sim.controller.actuator == "lead" and lead_sim.controller.lag_hat == (0.2,) * 3
    assert {c["lead_filter"] for c in lead_grid} == set(study.LEAD_FILTERS)
    assert realistic["dob+lead+kf"][0].nav.navigation == "kalman" and realistic["dob"][0].nav.navigation == "none"


def _cmp(ratio, rate=1.0, lost=0):
    """A validation comparison with the given paired ratio (all axes), yaw rate over the base's (the others equal)
    and lost rollouts."""
    block = lambda r: {a: r for a in ("x", "y", "psi")}
    outcomes = lambda n: {"tracked": 10 - n, "heading_lost": n, "diverged": 0}
    return {"ratio": block(ratio), "base": {"control_rate": block(100.0), "outcomes": outcomes(0)},
            "row": {"control_rate": {"x": 100.0, "y": 100.0, "psi": 100.0 * rate}, "outcomes": outcomes(lost)}}


def test_study_choice_is_the_best_ratio_within_the_bounds():
    """The chosen setup is the lowest paired ratio among those within 1.2x the base's rate and no more lost
    rollouts; a better ratio bought with 1.3x the rate, or with a lost rollout, is passed over; with none within
    the bounds the lowest ratio is chosen and flagged (the bound holds on every axis: yaw alone can break it)."""
    study = _study()
    val = {"a": _cmp(0.5), "b": _cmp(0.2, rate=1.3), "c": _cmp(0.1, lost=1), "d": _cmp(0.6, rate=1.2)}
    assert study.choose(val) == ("a", True)
    assert study.choose({"b": val["b"], "c": val["c"]}) == ("c", False)


def test_per_seed_ratios_pair_each_seed_with_its_own_base_and_drop_its_diverged():
    """Seed 0's residual doubles its base's MSE, seed 1's halves it; a scenario diverged under either is left out
    of its seed. Catches the seeds zipped against the wrong base (3.25), the pooled median reported for each seed
    (2 for both), and a diverged scenario's ratio kept (seed 1's median pulled to 50)."""
    study = _study()
    per = lambda m: {"mse": np.stack([m, m, m]), "mse_steady": np.stack([m, m, m])}
    base = [(per(np.array([1.0, 2.0, 3.0, 4.0])), np.zeros(4, bool)),
            (per(np.array([4.0, 8.0, 1.0, 1.0])), np.zeros(4, bool))]
    row = [(per(np.array([2.0, 4.0, 6.0, 8.0])), np.zeros(4, bool)),
           (per(np.array([2.0, 4.0, 100.0, 100.0])), np.array([False, False, True, True]))]
    got = study.per_seed_ratios(base, row)
    assert [q["x"] for q in got] == [pytest.approx(2.0), pytest.approx(0.5)]
    assert all(q["x"] == q["y"] == q["psi"] for q in got)


def test_rate_weight_is_sized_to_the_base_command_change():
    """rate_weight = sum_i Q_i MSE_i / sum_i (d_i / s_i)^2 with the SIZED Q and action scale s, and d_i the RMS
    change per sample of the base's applied tau, which equals the RMS of the sample-to-sample difference of the
    applied tau in `make_rollout`'s trace of the same rollouts. Catches the rate sized with the former scale or
    the unnormalised Q, and a difference taken across axes or rollouts instead of samples."""
    from auvjax.rollout import make_rollout

    cfg = with_fields(preset_config("tiny"), scale_from_base=2.0, reward_from_base=True, rate_from_base=True,
                      controller="dob")
    sized, record = size_to_base(cfg, seed=5, num_rollouts=4)
    axes = ("x", "y", "psi")
    error = sum(q * record["mse_median"][a] for q, a in zip(sized.env.q_weight, axes))
    rate = sum((record["tau_change_rms"][a] / s) ** 2 for s, a in zip(sized.env.action_scale, axes))
    assert not sized.env.rate_from_base
    assert sized.env.rate_weight == pytest.approx(error / rate, rel=1e-9) == pytest.approx(record["rate_weight"])
    sim = cfg.env.sim.replace(horizon=cfg.eval_horizon)
    key = jax.random.key(7)
    levels = base_levels(sim, key, 4)
    tau = np.asarray(make_rollout(sim, 4, trajectory=True)(key)[2].tau, np.float64)
    rms = np.sqrt((np.diff(tau, axis=0) ** 2).mean(axis=(0, 2)))
    assert levels["diverged"] == 0
    np.testing.assert_allclose([levels["tau_change_rms"][a] for a in axes], rms, rtol=1e-4)


def test_study_ablations_flag_takes_a_subset_in_the_study_order(capsys):
    """--ablations runs the named steps in the study's (cumulative) order whatever order they are named in; an
    unknown or repeated name is one line and exit 2. Catches the steps run in the order typed (a later step's
    row before the one it adds to) and a typo taken silently."""
    study = _study()
    args = study.parse(["--ablations", "scale+reward+actuator+history,scale"])
    assert args.ablations == ["scale", "scale+reward+actuator+history"]
    assert study.parse([]).ablations == list(study.ABLATIONS)
    assert study.ABLATIONS["scale+reward+actuator+history"]["obs_history"] == study.HISTORY == 4
    for bad in ("scale,bogus", "scale,scale"):
        with pytest.raises(SystemExit) as exc:
            study.parse(["--ablations", bad])
        err = capsys.readouterr().err.strip()
        assert exc.value.code == 2 and len(err.splitlines()) == 1 and "argument --ablations" in err


def _lead_bound():
    """experiments/lead_bound.py as a module."""
    _study()  # puts experiments/ on the path
    import lead_bound

    return lead_bound


def _summary(mse, rate=1.0, lost=0):
    """A rollout summary with the given median MSE (all axes), yaw rate over 100 and lost rollouts."""
    block = lambda v: {a: v for a in ("x", "y", "psi")}
    return {"mse_median": block(mse), "control_rate": {"x": 100.0, "y": 100.0, "psi": 100.0 * rate},
            "outcomes": {"tracked": 10 - lost, "heading_lost": lost, "diverged": 0}}


def test_lead_bound_chooses_the_best_cell_inside_the_rate_bound():
    """The lead screen chooses the lowest median MSE among the cells within 1.2x DOB's rate and no more lost
    rollouts, passing over a better cell at 1.3x the yaw rate or with a lost rollout, and none when no cell is
    within. Catches the bound dropped (the 2.6x-rate lead law chosen, as in the main study) or read on one axis."""
    lb = _lead_bound()
    base = _summary(1.0)
    cells = [_summary(0.5), _summary(0.2, rate=1.3), _summary(0.1, lost=1), _summary(0.6, rate=1.2)]
    assert lb.choose_cell(cells, base) == 0
    assert lb.choose_cell(cells[1:3], base) is None


def test_lead_bound_grid_sits_on_dobs_bandwidth_and_reaches_the_full_inversion():
    """Every cell keeps DOB's chosen bandwidth, k1 = kv, and the grid holds the plant's own lag (0.2 s) beside the
    partial inversions, with the main study's rate filters among its own: 3 gains x 6 filters x 3 lag models."""
    lb = _lead_bound()
    cells = lb.lead_cells({"dob_bandwidth": 30.0, "k1": 1.0, "kv": 1.0})
    assert len(cells) == 54 and all(c["dob_bandwidth"] == 30.0 and c["k1"] == c["kv"] for c in cells)
    assert {c["lag_hat"] for c in cells} == {0.05, 0.1, 0.2}
    assert set(lb.LEAD_FILTERS) <= {c["lead_filter"] for c in cells}
    wide = lb.lead_cells({"dob_bandwidth": 30.0, "k1": 1.0, "kv": 1.0}, (3.0, 30.0))  # --bandwidths 3,30
    assert len(wide) == 108 and [c for c in wide if c["dob_bandwidth"] == 30.0] == cells
    assert [{**c, "dob_bandwidth": 30.0} for c in wide if c["dob_bandwidth"] == 3.0] == cells


def test_lead_bound_extremes_read_the_worse_of_x_and_y():
    """The report's best cell within the bound, best at any rate and cheapest at half DOB's error judge a cell by the
    larger of its x and y medians over DOB's: a cell low in x but not in y is neither best nor at half (a report
    reading x alone, or the smaller of the two, picks it)."""
    lb = _lead_bound()
    dob = _summary(1.0)
    cell = lambda x, y, rate, within: {"cell": {"x": x}, "within": within, "mse_median": {"x": x, "y": y, "psi": 1.0},
                                       "control_rate": {"x": 100.0 * rate, "y": 100.0, "psi": 100.0}}
    cells = [cell(0.1, 0.9, 1.0, True), cell(0.6, 0.6, 1.1, True), cell(0.4, 0.45, 3.0, False),
             cell(0.2, 0.3, 5.0, False)]
    inside, best, cheap = lb.extremes(cells, dob)
    assert inside[0] is cells[1] and best[0] is cells[3] and cheap[0] is cells[2] and cheap[2] == pytest.approx(3.0)
    assert lb.extremes(cells[:2], dob)[2] is None


def test_lead_bound_bandwidths_flag(capsys):
    """--bandwidths: dob (the tuned DOB's, None) or distinct values in (0, 1000]; anything else one line naming the
    flag, exit 2 (a zero bandwidth would screen a law without its observer)."""
    lb = _lead_bound()
    assert lb.parse([]).bandwidths is None
    assert lb.parse(["--bandwidths", "1,3,10,30"]).bandwidths == (1.0, 3.0, 10.0, 30.0)
    for bad in ("0,3", "3,3", "ten", "3,2000"):
        with pytest.raises(SystemExit) as exc:
            lb.parse(["--bandwidths", bad])
        err = capsys.readouterr().err.strip()
        assert exc.value.code == 2 and len(err.splitlines()) == 1 and "argument --bandwidths" in err
