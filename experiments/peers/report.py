"""The peer benchmark's report (experiments/bench_peers.py): the seeds' summary, the markdown tables, the versions,
and the `peers` object of the time-to-quality JSON."""
from __future__ import annotations

import importlib.metadata
import math

import numpy as np

from auvjax.metrics import AXES
from auvjax.outcomes import OUTCOMES
from auvjax.sweep.spec import format_value
from auvjax.train import percent

VARIANT = "auvjax-set"  # auvjax with --auvjax-set's fields changed, trained beside the others when asked for
PEERS = ("sbx",)  # the libraries that go into the time-to-quality JSON's `peers` object
PEER_PACKAGES = ("sbx-rl", "stable-baselines3", "gymnasium", "torch", "jax", "jaxlib", "flax", "optax", "numpy")

def rate_over_oracle(control: dict) -> dict:
    """LRL's control rate over the oracle's per axis (None where the oracle's is 0), from a `_compact` result's
    `control`."""
    rate, floor = control["LRL"]["control_rate"], control["oracle"]["control_rate"]
    return {a: rate[a] / floor[a] if floor[a] else None for a in AXES}


def pair_key(lib: str) -> str:
    """The report's key of `lib`'s (auvjax or the VARIANT) pairing against sbx."""
    return f"paired_{lib.replace('-', '_')}_vs_sbx"


def peers_block(report: dict) -> dict:
    """The `peers` object for the time-to-quality JSON: per peer library its per-seed rows (and auvjax's, when it
    ran in the same run, for reference)."""
    libs = report["libraries"]
    keep = ("seed", "reached_s", "test_reduction", "test_reduction_median", "reached_chunk", "reached_vector_steps",
            "test_at", "test_outcomes", "train_s")
    rows = lambda lib: [{k: r[k] for k in keep} | {"final_test_reduction": r["final"]["reduction_of_means"]}
                        for r in libs[lib]["per_seed"]]
    out = {}
    for lib in PEERS:
        if lib in libs:
            out[lib] = {"per_seed": rows(lib), "summary": libs[lib]["summary"],
                        "versions": report["versions"], "hyperparameters": report["hyperparameters"][lib],
                        "eval_rollouts": report["eval_rollouts"], "budget": report["budget"],
                        "command": report["command"], "source": report["outputs"]["json"],
                        "auvjax_same_run": rows("auvjax") if "auvjax" in libs else None,
                        "note": "measured by experiments/bench_peers.py: the same stop rule, streams and clock as "
                                "bench ttq (reached_s: train wall seconds, compile included, evaluation "
                                "excluded), every seed compiling its own programs; see its differences list"}
    return out


def merge_peers(existing: dict, peers: dict) -> dict:
    """`existing` (a time-to-quality report) with its top-level `peers` replaced by `peers`; the rest kept."""
    return {**{k: v for k, v in existing.items() if k != "peers"}, "peers": peers}


def versions() -> dict:
    """Installed versions of the packages the comparison depends on (None where absent)."""
    out = {}
    for name in PEER_PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def summary(rows: list[dict]) -> dict:
    """Median reached_s over seeds (a seed that never reached counts as infinitely late) and median reductions."""
    reached = [r["reached_s"] for r in rows if r["reached_s"] is not None]
    median = float(np.median(reached + [math.inf] * (len(rows) - len(reached))))
    med = lambda get: {a: float(np.nanmedian([math.nan if get(r)[a] is None else get(r)[a] for r in rows]))
                       for a in AXES}
    return {"median_reached_s": median if math.isfinite(median) else None, "seeds_reached": len(reached),
            "seeds": len(rows), "median_test_reduction": med(lambda r: r["test_reduction"]),
            "median_final_test_reduction": med(lambda r: r["final"]["reduction_of_means"]),
            "median_train_s": float(np.median([r["train_s"] for r in rows]))}


def _axes(block, fmt=percent) -> str:
    return " / ".join("n/a" if block is None or block[a] is None else fmt(block[a]) for a in AXES)


def _num(value) -> str:
    return f"{value:.3g}"


def _sci(value) -> str:
    return f"{value:.2e}"


def _lost(outcomes: dict) -> str:
    return "/".join(str(outcomes[o]) for o in OUTCOMES)


def _quart(ratio: dict, a: str) -> str:
    m = ratio["median"][a]
    return "n/a" if m is None else f"{m:.3g} [{ratio['q25'][a]:.2g}, {ratio['q75'][a]:.2g}]"


def markdown(report: dict) -> str:
    """The .md report: per library and seed, the paired auvjax-vs-sbx table, hyperparameters and differences."""
    b, ev = report["budget"], report["eval_rollouts"]
    lines = ["# Peer benchmark: auvjax TD3 against sbx TD3", "",
             f"`{report['command']}` on {report['environment']['cpu_model']} ({report['environment']['cpu_count']} "
             f"CPUs, {report['environment']['backend']}), versions: "
             + ", ".join(f"{k} {v}" for k, v in report["versions"].items() if v) + ".", "",
             f"Preset `{report['preset']}`: {b['num_envs']} environments, {b['total_vector_steps']} vector steps "
             f"({b['episodes']} episodes x {b['episode_steps']} steps), {b['checkpoints']} checkpoints of "
             f"{b['chunk_vector_steps']} vector steps; validation {ev['validation']} and test {ev['test']} "
             f"rollouts of {report['eval_horizon_s']:g} s per seed (steady window from {report['steady_t0_s']:g} s).",
             "", f"Stop rule: {report['criterion']}.", "", f"Clock: {report['clock']}", "",
             "## Per library and seed", "",
             "| library | seed | reached_s | vector steps to reach | test reduction at reach x / y / psi | "
             "train_s (full budget) | final steady reduction of means x / y / psi | final steady median reduction "
             "x / y / psi | final paired median steady MSE x / y / psi, LRL (L) | final outcomes L; LRL "
             "(tracked/heading_lost/diverged) | training divergences |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for lib, block in report["libraries"].items():
        for r in block["per_seed"]:
            f = r["final"]
            reached = "not reached" if r["reached_s"] is None else f"{r['reached_s']:.1f}"
            steps = "-" if r["reached_vector_steps"] is None else str(r["reached_vector_steps"])
            at = _axes(r["test_reduction"]) if r["reached_s"] is not None else "-"
            lines.append(f"| {lib} | {r['seed']} | {reached} | {steps} | {at} | {r['train_s']:.1f} | "
                         f"{_axes(f['reduction_of_means'])} | {_axes(f['reduction_median'])} | "
                         f"{_axes(f['paired_median_mse']['LRL']['mse_steady'], _sci)} "
                         f"({_axes(f['paired_median_mse']['L']['mse_steady'], _sci)}) | "
                         f"{_lost(f['outcomes']['L'])}; {_lost(f['outcomes']['LRL'])} | "
                         f"{r['training']['diverged_episodes']} |")
    lines += ["", "| library | median reached_s | seeds reached | median test reduction x / y / psi | "
              "median final test reduction x / y / psi | median train_s |", "|---|---|---|---|---|---|"]
    for lib, block in report["libraries"].items():
        s = block["summary"]
        med = "not reached" if s["median_reached_s"] is None else f"{s['median_reached_s']:.1f}"
        lines.append(f"| {lib} | {med} | {s['seeds_reached']} of {s['seeds']} | {_axes(s['median_test_reduction'])} | "
                     f"{_axes(s['median_final_test_reduction'])} | {s['median_train_s']:.1f} |")
    lines += ["", "## Control effort of the final policies (test)", "",
              "What a thruster is asked for (issue 12's measures): the LRL control rate mean |tau_k - tau_k-1| / T "
              "and its ratio to the oracle's on the same scenarios (the oracle: the true model with the disturbance "
              "fed forward, exactly the work the task needs; issue 12 asks for at most 2x), the compensator's "
              "saturation fraction (|a| > 0.99; at most 0.05) and peak |tau|; means over each controller's "
              "non-diverged rollouts, per axis x / y / psi.", "",
              "| library | seed | LRL control rate [N/s, N/s, N m/s] | rate / oracle | saturation | peak abs(tau) "
              "[N, N, N m] | L's rate | oracle's rate |", "|---|---|---|---|---|---|---|---|"]
    for lib, block in report["libraries"].items():
        for r in block["per_seed"]:
            c = r["final"]["control"]
            lines.append(f"| {lib} | {r['seed']} | {_axes(c['LRL']['control_rate'], _num)} | "
                         f"{_axes(rate_over_oracle(c), _num)} | {_axes(c['LRL']['saturation_fraction'], _num)} | "
                         f"{_axes(c['LRL']['peak_tau'], _num)} | {_axes(c['L']['control_rate'], _num)} | "
                         f"{_axes(c['oracle']['control_rate'], _num)} |")
    for lib in ("auvjax", VARIANT):
        pair = report.get(pair_key(lib))
        if not pair:
            continue
        lines += ["", f"## {lib} against sbx, paired on the same test scenarios", "",
                  f"Final policies; per-rollout MSE ratio {lib} / sbx (below 1: {lib} tracks better), median "
                  "[q25, q75]; a scenario that diverged under either is left out.", "",
                  f"| seed | kept | left out ({lib} only / sbx only / both) | ratio x | y | psi | steady ratio x | y | "
                  "psi |", "|---|---|---|---|---|---|---|---|---|"]
        for label, p in [(str(r["seed"]), r) for r in pair["per_seed"]] + [("pooled", pair["pooled"])]:
            e = p["excluded_by"]
            lines.append(f"| {label} | {p['n']} | {p['excluded']} ({e['auvjax_only']} / {e['sbx_only']} / "
                         f"{e['both']}) | " + " | ".join(_quart(p["ratio"], a) for a in AXES) + " | "
                         + " | ".join(_quart(p["steady_ratio"], a) for a in AXES) + " |")
    lines += ["", "## Hyperparameters", "", "| setting | auvjax | sbx |", "|---|---|---|"]
    hp = report["hyperparameters"]
    if "sbx" in hp and "auvjax" in hp:
        a, s = hp["auvjax"]["td3"], hp["sbx"]
        k = s["td3_kwargs"]
        for name, left, right in (
                ("actor / critic widths", f"{a['actor_hidden']} / {a['critic_hidden']}",
                 f"{s['policy_kwargs']['net_arch']['pi']} / {s['policy_kwargs']['net_arch']['qf']}"),
                ("batch size", a["batch_size"], k["batch_size"]), ("gamma", a["gamma"], k["gamma"]),
                ("tau (xi)", a["xi"], k["tau"]), ("policy delay", a["policy_delay"], k["policy_delay"]),
                ("target noise / clip", f"{a['policy_noise']} / {a['noise_clip']}",
                 f"{k['target_policy_noise']} / {k['target_noise_clip']}"),
                ("exploration noise sigma", a["expl_noise"], s["action_noise"]["sigma"][0]),
                ("actor / critic learning rate", f"{a['actor_lr']} / {a['critic_lr']}",
                 f"{k['learning_rate']} / {k['qf_learning_rate']}"),
                ("buffer size", hp["auvjax"]["buffer_size"], k["buffer_size"]),
                ("warm-up", f"{hp['auvjax']['warmup_steps']} vector steps",
                 f"learning_starts {k['learning_starts']} transitions"),
                ("updates per vector step", hp["auvjax"]["updates_per_step"],
                 f"gradient_steps {k['gradient_steps']}, train_freq {k['train_freq']}"),
                ("gradient clip (global norm)", a["max_grad_norm"], s["grad_clip_global_norm"]),
                ("CAPS temporal / spatial / sigma", f"{a['caps_temporal']} / {a['caps_spatial']} / {a['caps_sigma']}",
                 "not available")):
            lines.append(f"| {name} | {left} | {right} |")
    tables = [("Differences between the two setups", "auvjax", report["differences"])]
    variant = report.get("auvjax_set")
    if variant:
        tables.append((f"{VARIANT}: auvjax with " + ", ".join(f"{k} = {format_value(x)}"
                                                             for k, x in variant["fields"].items()),
                       VARIANT, variant["differences"]))
    for heading, column, rows in tables:
        lines += ["", f"## {heading}", "", f"| topic | {column} | sbx |", "|---|---|---|"]
        lines += [f"| {d['topic']} | {d['auvjax']} | {d['sbx']} |" for d in rows]
    return "\n".join(lines) + "\n"
