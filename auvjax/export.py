"""Export a run's trained actor as an ONNX model (the optional extra `export`): `python -m auvjax.export RUN --out
policy.onnx`.

The model maps the observation `obs` (batch, obs_dim) float32, built as `auvjax.env.observe` builds it (the layout,
entry by entry, is in the metadata `observation_layout`: obs[i] = quantity / scale, and docs/ecosystem.md), through
the actor's MLP (Dense + relu per hidden layer, Dense, tanh) to `action` (batch, 3) in [-1, 1] and `tau_extra`
(batch, 3) = action x action_scale [N, N, N m], the force added to the backstepping law's tau (after the run's
comp_lowpass, when it has one: that filter keeps state, so it stays with the caller). The metadata also holds the
preset (the name whose config the run's equals, or null), the git commit (the run's when it recorded one, else
the exporting tree's, or null), the training seed and the run's whole config. The model is checked in onnxruntime
against the JAX actor on a few observations before it is written (atomically).
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np

from auvjax import checkpoint, cli, files
from auvjax import env as envlib
from auvjax.config import config_to_dict
from auvjax.td3 import policy_apply
from auvjax.train import PRESETS, preset_config
from auvjax.trainer import ACT_DIM, TrainConfig

PROG = "python -m auvjax.export"
OPSET = 17
UNITS = {"vel": ("m/s", "m/s", "rad/s"), "err": ("m", "m", "rad"), "int": ("m s", "m s", "rad s"),
         "acc": ("m/s^2", "m/s^2", "rad/s^2"), "force": ("N", "N", "N m")}


def observation_layout(cfg: envlib.EnvConfig) -> list[dict]:
    """The observation entry by entry, as `auvjax.env.observe` builds it: {"index", "name", "scale", "unit"} with
    obs[index] = quantity / scale; "(body)" marks a vector rotated into the body frame by J(psi)^T."""
    vel = (cfg.vel_scale, cfg.vel_scale, cfg.vel_scale / 10)
    err = (cfg.err_scale, cfg.err_scale, cfg.err_scale / 5)
    force = tuple(cfg.action_scale)

    def axes(names, scale, unit, body=False):
        return [{"name": n + (" (body)" if body else ""), "scale": float(s), "unit": u}
                for n, s, u in zip(names, scale, unit)]

    def of(q):
        return [f"{q}_{a}" for a in ("x", "y", "psi")]

    nu, nu_err = ("u", "v", "r"), ("u - u_c", "v - v_c", "r - r_c")
    prev = axes(of("tau_extra_prev"), force, UNITS["force"]) if cfg.prev_action_obs else []
    if cfg.observation == "relative":
        acc = (cfg.acc_scale, cfg.acc_scale, cfg.acc_scale / 10)
        integral = tuple(cfg.int_scale * e for e in err)
        out = (axes(of("e"), err, UNITS["err"], True) + axes(of("z"), integral, UNITS["int"], True)
               + axes(nu, vel, UNITS["vel"]) + axes(nu_err, vel, UNITS["vel"])
               + axes(of("eta_d_dot"), vel, UNITS["vel"], True) + axes(of("eta_d_ddot"), acc, UNITS["acc"], True)
               + axes(of("tau_nominal"), force, UNITS["force"]) + prev)
    else:
        pose = lambda x, y, psi: (axes((x, y), (cfg.pos_scale,) * 2, ("m", "m"))
                                  + axes((f"sin({psi})", f"cos({psi})"), (1.0, 1.0), ("1", "1")))
        out = pose("x_d", "y_d", "psi_d") + pose("x", "y", "psi") + axes(nu, vel, UNITS["vel"])
        if cfg.observation == "extended":
            out += (axes(of("e"), err, UNITS["err"]) + axes(nu_err, vel, UNITS["vel"])
                    + axes(of("tau_nominal"), force, UNITS["force"]) + prev)
    if envlib.with_estimate(cfg):
        out += axes(of("d_hat"), force, UNITS["force"])  # the observer's estimate, a body-frame force already
    return [{"index": i, **entry} for i, entry in enumerate(out)]


def actor_layers(cfg: TrainConfig, actor_params) -> list[tuple[np.ndarray, np.ndarray]]:
    """The actor's (kernel, bias) per Dense layer, hidden ones first, as float32; FileFormatError (one line) unless
    they are the shapes `cfg`'s actor has (obs_dim -> actor_hidden -> 3)."""
    widths = (envlib.obs_dim(cfg.env), *cfg.td3.actor_hidden, ACT_DIM)
    names = [f"hidden_{i}" for i in range(len(cfg.td3.actor_hidden))] + ["out"]
    params = actor_params.get("params") if isinstance(actor_params, dict) else None
    if not isinstance(params, dict) or set(params) != set(names):
        raise files.FileFormatError(f"the checkpoint's actor does not have the layers {', '.join(names)} of this "
                                    "config's actor_hidden")
    layers = []
    for name, n_in, n_out in zip(names, widths[:-1], widths[1:]):
        layer = params[name]
        kernel, bias = (np.asarray(layer.get(k), np.float32) if isinstance(layer, dict) else None
                        for k in ("kernel", "bias"))
        if kernel is None or kernel.shape != (n_in, n_out) or bias.shape != (n_out,):
            raise files.FileFormatError(f"the checkpoint's actor layer {name} is not {n_in} -> {n_out} as this "
                                        "config's observation and actor_hidden need")
        if not (np.isfinite(kernel).all() and np.isfinite(bias).all()):
            raise files.FileFormatError(f"the checkpoint's actor layer {name} holds non-finite values")
        layers.append((kernel, bias))
    return layers


def build_model(layers, action_scale, metadata: dict):
    """The ONNX model obs -> (action, tau_extra): MatMul + Add + Relu per hidden layer, MatMul + Add + Tanh, Mul by
    the action scale; `metadata` (strings or JSON-able values) as its metadata_props."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    nodes, inits, x = [], [], "obs"
    for i, (kernel, bias) in enumerate(layers):
        last = i == len(layers) - 1
        inits += [numpy_helper.from_array(kernel, f"W{i}"), numpy_helper.from_array(bias, f"b{i}")]
        nodes += [helper.make_node("MatMul", [x, f"W{i}"], [f"mm{i}"]),
                  helper.make_node("Add", [f"mm{i}", f"b{i}"], [f"pre{i}"]),
                  helper.make_node("Tanh" if last else "Relu", [f"pre{i}"], ["action" if last else f"h{i}"])]
        x = f"h{i}"
    inits.append(numpy_helper.from_array(np.asarray(action_scale, np.float32), "action_scale"))
    nodes.append(helper.make_node("Mul", ["action", "action_scale"], ["tau_extra"]))
    info = lambda name, width: helper.make_tensor_value_info(name, TensorProto.FLOAT, ["batch", width])
    graph = helper.make_graph(nodes, "auvjax_compensator", [info("obs", layers[0][0].shape[0])],
                              [info("action", ACT_DIM), info("tau_extra", ACT_DIM)], inits)
    model = helper.make_model(graph, producer_name="auvjax", opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = 8
    helper.set_model_props(model, {k: v if isinstance(v, str) else json.dumps(v) for k, v in metadata.items()})
    onnx.checker.check_model(model)
    return model


def preset_of(cfg: TrainConfig) -> str | None:
    """The preset whose config `cfg` equals, or None (a run with flags changed)."""
    return next((name for name in sorted(PRESETS) if preset_config(name) == cfg), None)


def source_commit() -> str | None:
    """The git commit of the tree this package is imported from (with "-dirty" for uncommitted changes), or None."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("-dirty" if dirty else "") if head else None


def metadata(cfg: TrainConfig, run: dict) -> dict:
    """The model's metadata_props: observation layout, units, preset, commit, training seed, config."""
    commit = run.get("commit")
    return {"producer": "auvjax", "inputs": "obs: (batch, obs_dim) float32, built as auvjax.env.observe builds it "
            "(observation_layout: obs[index] = quantity / scale)",
            "outputs": "action: (batch, 3) in [-1, 1]; tau_extra = action * action_scale: (batch, 3) [N, N, N m], "
                       "added to the backstepping tau (after comp_lowpass when it is positive)",
            "observation": cfg.env.observation, "obs_dim": envlib.obs_dim(cfg.env),
            "observation_layout": observation_layout(cfg.env), "action_scale": list(cfg.env.action_scale),
            "action_units": ["N", "N", "N m"], "comp_lowpass_s": cfg.env.sim.comp_lowpass,
            "sample_time_s": cfg.env.sim.dt, "preset": preset_of(cfg),
            "commit": commit if commit is not None else source_commit(),
            "commit_of": "run" if commit is not None else "export", "training_seed": run["seed"],
            "config": config_to_dict(cfg)}


def load_run(directory: Path) -> tuple[TrainConfig, list, dict]:
    """(config, actor layers, run.json) of a run folder; FileFormatError (one line) for anything missing, corrupt
    or mismatched."""
    directory = Path(directory)
    if not directory.is_dir():
        raise files.FileFormatError(f"{directory} is not a run folder")
    cfg = checkpoint.load_config(directory, TrainConfig())
    run = checkpoint.load_run(directory)
    raw = checkpoint.read_state_dict(directory / checkpoint.CHECKPOINT)
    agent = raw.get("agent")
    if not isinstance(agent, dict) or "actor_params" not in agent:
        raise files.FileFormatError(f"{directory / checkpoint.CHECKPOINT} holds no actor")
    return cfg, actor_layers(cfg, agent["actor_params"]), run


def check_against_jax(model, cfg: TrainConfig, layers, num: int = 64) -> float:
    """The largest |onnxruntime - JAX actor| over `num` random observations (N(0, 1)), in action units."""
    import onnxruntime

    params = {"params": {name: {"kernel": k, "bias": b} for name, (k, b) in zip(
        [f"hidden_{i}" for i in range(len(layers) - 1)] + ["out"], layers)}}
    obs = np.random.default_rng(0).normal(size=(num, envlib.obs_dim(cfg.env))).astype(np.float32)
    session = onnxruntime.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    got = session.run(["action"], {"obs": obs})[0]
    return float(np.max(np.abs(got - np.asarray(jax.device_get(policy_apply(cfg.td3, params, obs))))))


def main(argv=None) -> int:
    """CLI entry point."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("run", metavar="RUN", help="a run folder of python -m auvjax.train (config.json, run.json, "
                   "checkpoint.msgpack)")
    p.add_argument("--out", required=True, metavar="FILE", help="the ONNX model to write, e.g. policy.onnx")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError as err:
        cli.fail(PROG, f"needs the optional extra export (pip install -e \".[export]\"): {err}")
    if not args.out.strip():
        cli.fail(PROG, "argument --out: expected a file name, got an empty string")
    try:
        cfg, layers, run = load_run(Path(args.run))
        checkpoint.refuse_history(cfg.env, "an ONNX model (one observation in)")
    except files.FileFormatError as err:
        cli.fail(PROG, f"argument RUN: {err}")
    out = cli.output_file(PROG, "--out", args.out)
    model = build_model(layers, cfg.env.action_scale, metadata(cfg, run))
    gap = check_against_jax(model, cfg, layers)
    if not gap <= 1e-5:
        print(f"{PROG}: error: onnxruntime differs from the JAX actor by {gap:.3g}; nothing written", file=sys.stderr)
        return 1
    with cli.writing(PROG, "--out", out):
        files.write_bytes(out, model.SerializeToString())
    print(f"wrote {out}: obs ({envlib.obs_dim(cfg.env)}, {cfg.env.observation}) -> action, tau_extra; actor "
          f"{' x '.join(map(str, cfg.td3.actor_hidden))}; preset {preset_of(cfg)}; seed {run['seed']}; "
          f"onnxruntime within {gap:.1e} of JAX")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
