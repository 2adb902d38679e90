"""Vectorised closed-loop rollouts: `lax.scan` over time, `vmap` over N randomised rollouts (batch last).

`python -m auvjax.rollout` simulates a controller on randomised rollouts, prints a per-axis table and writes
`metrics.json` and `trajectory.png`; `--devices K` splits the rollouts over K devices (on a CPU, one per core; by
default the host's cores, or the largest number below them that divides `--num-rollouts`). `--out` is checked
before any work; `--compile-cache` (or AUVJAX_COMPILE_CACHE) moves or disables the persistent compilation cache.
"""
from __future__ import annotations

import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct
from jax.sharding import Mesh

from auvjax import closed_loop as cl
from auvjax import programs
from auvjax.dynamics import column
from auvjax.metrics import AXES, Accum, accum_init, accumulate, finalize, highpass
from auvjax.outcomes import OUTCOMES, classify
from auvjax.sharding import constrain_batch
from auvjax.stats import summarize

Compensator = Callable[[cl.Measurement], jax.Array]


class Stateful(NamedTuple):
    """A compensator with a memory from sample to sample (e.g. a window of past observations): `start(measurement)
    -> memory` at the first sample, then `apply(measurement, memory, *comp_args) -> (tau_extra, memory)` at every
    sample, the first included; both for one rollout."""

    start: Callable
    apply: Callable


@struct.dataclass
class Trace:
    """A recorded trajectory, shape (steps, 3, N) per vector field, (steps, N) for flags."""

    t: jax.Array
    eta: jax.Array
    nu: jax.Array
    eta_d: jax.Array
    e: jax.Array
    tau_nominal: jax.Array
    tau_extra: jax.Array
    tau: jax.Array
    diverged: jax.Array


def batched(fn, in_axes):
    """vmap over rollouts with the batch on the last axis of inputs and outputs (structure of arrays)."""
    return jax.vmap(fn, in_axes=in_axes, out_axes=-1)


def is_stochastic(cfg: cl.SimConfig) -> bool:
    """Whether the disturbance or the sensors draw fresh random numbers every step."""
    return cfg.sensors.sensor_noise or any(c in cfg.disturbance.components for c in ("noise", "current"))


def draw_batch(key, cfg: cl.SimConfig, num_rollouts: int, t0=0.0):
    """Per-rollout scenarios, initial loop states and step keys for N rollouts."""
    keys = jax.random.split(key, (num_rollouts, 2))
    scen, dstate = jax.vmap(lambda k: cl.draw_scenario(k, cfg, t0), out_axes=-1)(keys[:, 0])
    state = batched(lambda s, d: cl.initial_state(cfg, s, d), (-1, -1))(scen, dstate)
    # Every rollout starts at the same mission time: keep it unbatched, so the reference and the time-dependent
    # disturbance are evaluated once per sample for the whole batch.
    return scen.replace(t0=jnp.asarray(t0, cfg.jdtype)), state, keys[:, 1]


def make_rollout(cfg: cl.SimConfig, num_rollouts: int, trajectory: bool = False,
                 compensator: Compensator | None = None, mesh: Mesh | None = None, action_scale=None,
                 cache_key=None):
    """A jitted `run(key, *comp_args) -> (per_rollout_metrics, diverged, trace or None)` for N randomised rollouts.

    The per-rollout metrics include `outcome`, each rollout's code in `outcomes.OUTCOMES`.

    Draws are vmapped per rollout; the closed-loop step then runs natively on the batch-last arrays (3, N), so
    each sample is a few fused elementwise loops. `compensator(measurement) -> tau_extra` (one rollout's
    measurement in, its correction out) adds a learned or any other correction to the law's tau; it is vmapped. A
    `Stateful` compensator has its memory started on each rollout's first measurement and carried along.
    Extra arguments of `run` are passed on as `compensator(measurement, *comp_args)`: pass the policy parameters
    that way to compile once and evaluate many parameter sets. The correction reaches the thrusters through
    `closed_loop.compensation` (the optional low-pass); `action_scale` (force per unit action) turns it back into the
    compensator's normalised action for its saturation fraction (0 when not given).

    `mesh` (a `sharding.batch_mesh()`) splits the rollouts into one block per device, with the results of one
    device to float rounding; num_rollouts must then be a multiple of the mesh size.

    Without a mesh the program goes through the executable cache (`programs.cached_jit`: a new process loads it
    and traces nothing) when everything it closes over is a plain value: the config, and for a compensator
    `cache_key`, a hashable naming all it was built from (its configs; without one it is jitted afresh).
    """
    if mesh is not None and num_rollouts % mesh.size:
        raise ValueError(f"num_rollouts ({num_rollouts}) must be a multiple of the number of devices ({mesh.size})")
    steps, dt = cfg.num_steps, cfg.dt
    stochastic = is_stochastic(cfg)

    hp = highpass(cfg.hf_cutoff, dt)

    stateful = isinstance(compensator, Stateful)
    axes_of = lambda meas: jax.tree.map(lambda x: -1 if x.ndim else None, meas)  # the shared time stays unbatched

    def step_all(scen, state: cl.LoopState, memory, acc: Accum, key, t, in_steady, comp_args):
        meas = cl.measure(cfg, scen, state, t)
        if compensator is None:
            raw = jnp.zeros_like(meas.nu)
        elif stateful:
            raw, memory = batched(lambda m, w: compensator.apply(m, w, *comp_args), (axes_of(meas), -1))(meas, memory)
        else:
            raw = batched(lambda m: compensator(m, *comp_args), (axes_of(meas),))(meas)
        tau_extra = cl.compensation(cfg, state, raw)
        nxt = cl.advance(cfg, scen, state, meas, tau_extra, key)
        tau, sat = cl.applied_tau(cfg, meas, tau_extra)
        action = jnp.zeros_like(raw) if action_scale is None else raw / column(action_scale, raw)
        acc = accumulate(acc, meas.e_true, tau, sat, action, in_steady, dt, hp)
        rec = Trace(jnp.broadcast_to(meas.t, nxt.diverged.shape), state.plant.eta, state.plant.nu, meas.eta_d,
                    meas.e_true, meas.tau_nominal, tau_extra, tau, nxt.diverged) if trajectory else None
        return nxt, memory, acc, rec

    def run(key, *comp_args):
        scen, state, step_keys = draw_batch(key, cfg, num_rollouts)
        acc = batched(lambda _: accum_init(cfg.jdtype), -1)(jnp.zeros(num_rollouts))
        memory = None
        if stateful:
            first = cl.measure(cfg, scen, state, jnp.zeros((), cfg.jdtype))
            memory = batched(compensator.start, (axes_of(first),))(first)
        scen, state, step_keys, acc, memory = constrain_batch((scen, state, step_keys, acc, memory), mesh)

        def body(carry, k):
            state, memory, acc = carry
            t = k.astype(cfg.jdtype) * dt
            keys = jax.vmap(jax.random.fold_in, (0, None))(step_keys, k) if stochastic else step_keys
            state, memory, acc, rec = step_all(scen, state, memory, acc, keys, t, t >= cfg.steady_t0, comp_args)
            return constrain_batch((state, memory, acc), mesh), rec

        (state, _, acc), trace = jax.lax.scan(body, (state, memory, acc), jnp.arange(steps))
        per = finalize(acc, dt)
        per["outcome"] = classify(per, state.diverged, cfg)
        return per, state.diverged, trace

    if mesh is not None or (compensator is not None and cache_key is None):
        return jax.jit(run)
    origin = () if compensator is None else ((compensator.apply if stateful else compensator).__module__,)
    return programs.cached_jit(run, closure=(cfg, num_rollouts, trajectory, action_scale, cache_key), sources=origin)


# XLA's temporaries within a sample (the RK4 stages, the law's and the metrics' intermediates) on top of the state
# the batch carries from sample to sample: a margin, measured at about 3x on the CPU for the paper's loop.
TEMPORARIES = 4


def memory_need(cfg: cl.SimConfig, num_rollouts: int) -> int:
    """Bytes a batch of `num_rollouts` rollouts needs: TEMPORARIES x what it carries from sample to sample (the
    scenarios, loop states, keys and metric accumulators, from `jax.eval_shape`: nothing is allocated)."""
    from auvjax.sweep.memory import nbytes  # the sweep's estimate of a pytree's bytes

    carry = jax.eval_shape(lambda k: (draw_batch(k, cfg, num_rollouts),
                                      batched(lambda _: accum_init(cfg.jdtype), -1)(jnp.zeros(num_rollouts))),
                           jax.random.key(0))
    return TEMPORARIES * nbytes(carry)


def check_memory(cfg: cl.SimConfig, num_rollouts: int, flag: str, batches: int = 1) -> None:
    """Raise UsageError naming `flag` when `batches` batches of `num_rollouts` rollouts (run one after the other,
    each kept until the end) would not fit in the memory available (a device's, else the host's); before any
    allocation, as the sweep refuses a population that will not fit."""
    from auvjax.cli import UsageError
    from auvjax.sharding import device_memory_bytes, host_memory_bytes
    from auvjax.sweep.memory import gb

    need = batches * memory_need(cfg, num_rollouts)
    device = jax.devices()[0]
    avail = (device_memory_bytes(device) if device.platform != "cpu" else None) or host_memory_bytes()
    if need > avail:
        fit = max(1, num_rollouts * avail // need)
        raise UsageError(f"argument {flag}: {num_rollouts} rollouts need ~{gb(need)} but {gb(avail)} is available "
                         f"on this {device.platform}; use {fit} or fewer")


def evaluate(cfg: cl.SimConfig, key, num_rollouts: int, compensator: Compensator | None = None, *comp_args) -> dict:
    """Run N rollouts and return the aggregated metrics (`stats.summarize`) as plain Python."""
    per, diverged, _ = make_rollout(cfg, num_rollouts, compensator=compensator)(key, *comp_args)
    return summarize(jax.device_get(per), jax.device_get(diverged))


def main(argv=None) -> int:
    """CLI entry point."""
    from auvjax import cli, report
    from auvjax.config import config_to_dict
    from auvjax.plots import plot_trajectory
    from auvjax.scenarios import SCENARIOS, with_scenario
    from auvjax.sharding import to_host

    parser = cli.ArgumentParser(prog="python -m auvjax.rollout", description=__doc__.splitlines()[0])
    base = cl.SimConfig()
    cli.add_config_flags(parser, base)
    parser.add_argument("--model-error", type=cli.bounded(float, 0.0, 0.9),
                        default=None, metavar="EPS", help="set both --eps-mass and --eps-damp to EPS (0 <= EPS <= 0.9)")
    parser.add_argument("--scenario", default="paper", choices=sorted(SCENARIOS),
                        help="scenario preset the other flags modify (auvjax/scenarios.py: realistic adds sensor "
                        "noise, thrust limits and lag, a current) [default: paper]")
    parser.add_argument("--num-rollouts", type=cli.bounded(int, 1, 1 << 22),
                        default=256, metavar="N", help="randomised rollouts (1 to 4194304) [default: 256]")
    parser.add_argument("--seed", type=cli.bounded(int, 0, 2**31 - 1),
                        default=0, help="PRNG seed [default: 0]")
    parser.add_argument("--out", default="runs/rollout",
                        help="output folder, checked writable before any work [default: runs/rollout]")
    cli.add_devices_flag(parser, what="--num-rollouts")
    cli.add_compile_cache_flag(parser)
    args = parser.parse_args(argv)
    try:
        cfg = cli.config_from_args(with_scenario(base, args.scenario), args)
        if args.model_error is not None:
            cfg = cfg.replace(plant=cfg.plant.replace(eps_mass=args.model_error, eps_damp=args.model_error))
        validate(cfg)
    except cli.UsageError as err:
        cli.fail(parser.prog, str(err))
    cli.refuse_ignored(parser.prog, args, ignored_fields(cfg))
    cli.use_compile_cache(args.compile_cache, parser.prog)
    mesh = cli.devices_mesh(parser.prog, args.devices, args.num_rollouts)  # before the first JAX operation
    out = cli.output_dir(parser.prog, "--out", args.out)
    try:
        check_memory(cfg, args.num_rollouts, "--num-rollouts")
    except cli.UsageError as err:
        cli.fail(parser.prog, str(err))
    run = make_rollout(cfg, args.num_rollouts, mesh=mesh)

    start = time.perf_counter()
    key = jax.random.key(args.seed)
    per, diverged, _ = run(key)
    devices_used = len(diverged.sharding.device_set)
    summary = summarize(*to_host((per, diverged)))
    elapsed = time.perf_counter() - start
    summary["config"] = config_to_dict(cfg)
    summary["seed"] = args.seed
    summary["devices"] = devices_used  # the rollouts ran split over this many devices
    _, _, trace = make_rollout(cfg, 1, trajectory=True)(key)
    with cli.writing(parser.prog, "--out", out):
        report.write(out / "metrics.json", summary)
        plot_trajectory(jax.device_get(trace), out / "trajectory.png", title=f"{cfg.controller.controller} controller")
    print(format_table({cfg.controller.controller: summary}))
    print(format_control({cfg.controller.controller: summary}))
    print(f"{args.num_rollouts} rollouts on {devices_used} device(s) in {elapsed:.1f} s, compile included")
    print(f"wrote {out / 'metrics.json'} and {out / 'trajectory.png'}")
    return 0


def ignored_fields(cfg: cl.SimConfig) -> dict[str, str]:
    """The fields that have no effect in `cfg` (field name -> the setting that would give them one)."""
    out = {}
    if cfg.reference.reference != "mix":
        out["families"] = "it needs --reference mix"
    if not cfg.reference.random_path:
        out.update(dict.fromkeys(("size_range", "speed_range"), "it needs --random-path true"))
    if not cfg.sensors.sensor_noise:
        out.update(dict.fromkeys(("eta_white", "eta_bias", "nu_white", "nu_bias"), "it needs --sensor-noise true"))
    if "current" not in cfg.disturbance.components:
        out.update(dict.fromkeys(("current_speed", "current_sigma", "current_tau"),
                                 "it needs a current in --disturbance, e.g. paper+current"))
    if cfg.controller.actuator == "none":
        out["lead_filter"] = "it needs --actuator lead"
        if not cfg.estimate_actuator:
            out["lag_hat"] = "it needs --actuator lead or --estimate-actuator true"
    if cfg.nav.navigation == "none":
        out["nav_accel_std"] = "it needs --navigation kalman"
    return out


def validate(cfg: cl.SimConfig) -> None:
    """Cross-field checks the per-flag bounds cannot express; raises UsageError naming the flag."""
    from auvjax.cli import UsageError
    from auvjax.disturbances import parse_components
    from auvjax.references import parse_families

    try:
        parse_components(cfg.disturbance.disturbance)
    except ValueError as err:
        raise UsageError(f"argument --disturbance: expected {err}, got {cfg.disturbance.disturbance!r}") from None
    try:
        parse_families(cfg.reference.families)
    except ValueError as err:
        raise UsageError(f"argument --families: expected {err}, got {cfg.reference.families!r}") from None
    for flag, (low, high) in (("--size-range", cfg.reference.size_range), ("--speed-range", cfg.reference.speed_range)):
        if low > high:
            raise UsageError(f"argument {flag}: expected LOW,HIGH with LOW <= HIGH, got {low:g},{high:g}")
    if cfg.disturbance.sin_freq_low > cfg.disturbance.sin_freq_high:
        raise UsageError("argument --sin-freq-low: must be <= --sin-freq-high")
    if cfg.num_steps < 1:
        raise UsageError("argument --horizon: must cover at least one sample time --dt")
    if cfg.dtype == "float64" and not jax.config.jax_enable_x64:
        raise UsageError("argument --dtype: float64 needs the environment variable JAX_ENABLE_X64=1")


def _cell(value, ci=None, width: int = 27) -> str:
    if value is None:
        return "n/a".rjust(width)
    return (f"{value:.3e}" + (f" ± {ci:.1e}" if ci is not None else "")).rjust(width)


def _quartile_cell(block: dict, name: str, a: str, width: int = 27) -> str:
    med, q25, q75 = (block[f"{name}_{k}"][a] for k in ("median", "q25", "q75"))
    return ("n/a" if med is None else f"{med:.2e} [{q25:.1e},{q75:.1e}]").rjust(width)


def format_table(rows: dict[str, dict]) -> str:
    """Per-axis MSE, whole horizon then steady window, one block per controller: the mean with its 95% CI, the
    median with quartiles and the mean over `tracked` rollouts only; then each controller's outcome counts."""
    lines = []
    for name, title in (("mse", "MSE, whole horizon"), ("mse_steady", "MSE, steady window")):
        lines.append(f"{title:<30}" + "".join(a.rjust(27) for a in AXES))
        for label, s in rows.items():
            lines.append(f"{label:<12}{'mean ± 95% CI':<18}" + "".join(_cell(s[name][a], s[name + "_ci95"][a])
                                                                        for a in AXES))
            lines.append(f"{'':<12}{'median [q25,q75]':<18}" + "".join(_quartile_cell(s, name, a) for a in AXES))
            lines.append(f"{'':<12}{'mean, tracked':<18}" + "".join(_cell(s["tracked"][name][a]) for a in AXES))
    for label, s in rows.items():
        lines.append(f"{label:<12}outcomes of {s['num_rollouts']}: "
                     + ", ".join(f"{name} {s['outcomes'][name]}" for name in OUTCOMES))
    return "\n".join(lines)


CONTROL = (("control_rate", "control rate mean |dtau|/T [N/s, N/s, N m/s]", ".4g"),
           ("hf_fraction", "power fraction above --hf-cutoff", ".3f"),
           ("peak_tau", "peak |tau| [N, N, N m]", ".4g"),
           ("saturation_fraction", "compensator saturation fraction (|a| > 0.99)", ".3f"))


def per_axis_text(block: dict, spec: str) -> str:
    """'x / y / psi' of a per-axis block formatted with `spec` ('n/a' where undefined)."""
    return "n/a" if block["x"] is None else " / ".join(format(block[a], spec) for a in AXES)


def format_control(rows: dict[str, dict]) -> str:
    """Control quality per controller and axis: rate, high-frequency power fraction, peak |tau|, compensator
    saturation (means over the non-diverged rollouts)."""
    lines = [f"{'control quality (x / y / psi)':<52}" + "".join(f"{label:>28}" for label in rows)]
    for name, title, spec in CONTROL:
        lines.append(f"{title:<52}" + "".join(per_axis_text(rows[k][name], spec).rjust(28) for k in rows))
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
