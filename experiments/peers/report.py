"""The peer benchmark's report (experiments/bench_peers.py): the seeds' summary, the markdown tables, the versions,
and the `peers` object of the time-to-quality JSON."""
from __future__ import annotations

import importlib.metadata
import math

import numpy as np

from auvjax import report as reports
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
    b, ev, env = report["budget"], report["eval_rollouts"], report["environment"]
    lines = reports.header(
        "Peer benchmark: auvjax TD3 against sbx TD3", report["command"],
        f"Backend `{env['backend']}`; versions: "
        + ", ".join(f"{k} {v}" for k, v in report["versions"].items() if v) + ".", prov=report.get(reports.KEY))
    lines += reports.paragraph(
        f"Preset `{report['preset']}`: {b['num_envs']} environments, {b['total_vector_steps']} vector steps "
        f"({b['episodes']} episodes x {b['episode_steps']} steps), {b['checkpoints']} checkpoints of "
        f"{b['chunk_vector_steps']} vector steps; validation {ev['validation']} and test {ev['test']} rollouts of "
        f"{report['eval_horizon_s']:g} s per seed (steady window from {report['steady_t0_s']:g} s).")
    lines += reports.paragraph(f"Stop rule: {report['criterion']}.") + reports.paragraph(f"Clock: {report['clock']}")

    def seed_row(lib, r):
        f, reached = r["final"], r["reached_s"] is not None
        return [lib, r["seed"], f"{r['reached_s']:.1f}" if reached else "not reached",
                "-" if r["reached_vector_steps"] is None else r["reached_vector_steps"],
                _axes(r["test_reduction"]) if reached else "-", f"{r['train_s']:.1f}",
                _axes(f["reduction_of_means"]), _axes(f["reduction_median"]),
                f"{_axes(f['paired_median_mse']['LRL']['mse_steady'], _sci)} "
                f"({_axes(f['paired_median_mse']['L']['mse_steady'], _sci)})",
                f"{_lost(f['outcomes']['L'])}; {_lost(f['outcomes']['LRL'])}", r["training"]["diverged_episodes"]]

    def summary_row(lib, s):
        med = "not reached" if s["median_reached_s"] is None else f"{s['median_reached_s']:.1f}"
        return [lib, med, f"{s['seeds_reached']} of {s['seeds']}", _axes(s["median_test_reduction"]),
                _axes(s["median_final_test_reduction"]), f"{s['median_train_s']:.1f}"]

    def control_row(lib, r):
        c = r["final"]["control"]
        return [lib, r["seed"], _axes(c["LRL"]["control_rate"], _num), _axes(rate_over_oracle(c), _num),
                _axes(c["LRL"]["saturation_fraction"], _num), _axes(c["LRL"]["peak_tau"], _num),
                _axes(c["L"]["control_rate"], _num), _axes(c["oracle"]["control_rate"], _num)]

    libs = report["libraries"]
    per_seed = [(lib, r) for lib, block in libs.items() for r in block["per_seed"]]
    lines += ["## Per library and seed", ""] + reports.table(
        ["library", "seed", "reached_s", "vector steps to reach", "test reduction at reach x / y / psi",
         "train_s (full budget)", "final steady reduction of means x / y / psi",
         "final steady median reduction x / y / psi", "final paired median steady MSE x / y / psi, LRL (L)",
         "final outcomes L; LRL (tracked/heading_lost/diverged)", "training divergences"],
        [seed_row(lib, r) for lib, r in per_seed])
    lines += [""] + reports.table(
        ["library", "median reached_s", "seeds reached", "median test reduction x / y / psi",
         "median final test reduction x / y / psi", "median train_s"],
        [summary_row(lib, block["summary"]) for lib, block in libs.items()])
    lines += ["", "## Control effort of the final policies (test)", ""] + reports.paragraph(
        "What a thruster is asked for (issue 12's measures): the LRL control rate mean |tau_k - tau_k-1| / T and its "
        "ratio to the oracle's on the same scenarios (the oracle: the true model with the disturbance fed forward, "
        "exactly the work the task needs; issue 12 asks for at most 2x), the compensator's saturation fraction "
        "(|a| > 0.99; at most 0.05) and peak |tau|; means over each controller's non-diverged rollouts, per axis "
        "x / y / psi.")
    lines += reports.table(["library", "seed", "LRL control rate [N/s, N/s, N m/s]", "rate / oracle", "saturation",
                            "peak abs(tau) [N, N, N m]", "L's rate", "oracle's rate"],
                           [control_row(lib, r) for lib, r in per_seed])
    for lib in ("auvjax", VARIANT):
        pair = report.get(pair_key(lib))
        if not pair:
            continue
        lines += ["", f"## {lib} against sbx, paired on the same test scenarios", ""] + reports.paragraph(
            f"Final policies; per-rollout MSE ratio {lib} / sbx (below 1: {lib} tracks better), median [q25, q75]; a "
            "scenario that diverged under either is left out.")
        rows = [(str(r["seed"]), r) for r in pair["per_seed"]] + [("pooled", pair["pooled"])]
        lines += reports.table(
            ["seed", "kept", f"left out ({lib} only / sbx only / both)", "ratio x", "y", "psi", "steady ratio x", "y",
             "psi"],
            [[label, p["n"], f"{p['excluded']} ({p['excluded_by']['auvjax_only']} / {p['excluded_by']['sbx_only']} / "
              f"{p['excluded_by']['both']})", *(_quart(p["ratio"], a) for a in AXES),
              *(_quart(p["steady_ratio"], a) for a in AXES)] for label, p in rows])
    lines += ["", "## Hyperparameters", ""] + reports.table(["setting", "auvjax", "sbx"], _hyperparameter_rows(
        report["hyperparameters"]))
    tables = [("Differences between the two setups", "auvjax", report["differences"])]
    variant = report.get("auvjax_set")
    if variant:
        tables.append((f"{VARIANT}: auvjax with " + ", ".join(f"{k} = {format_value(x)}"
                                                             for k, x in variant["fields"].items()),
                       VARIANT, variant["differences"]))
    for heading, column, rows in tables:
        lines += ["", f"## {heading}", ""] + reports.table(["topic", column, "sbx"],
                                                            [[d["topic"], d["auvjax"], d["sbx"]] for d in rows])
    return reports.document(lines)


def _hyperparameter_rows(hp: dict) -> list:
    """The hyperparameters table's rows (setting, auvjax, sbx); none unless both libraries ran."""
    if "sbx" not in hp or "auvjax" not in hp:
        return []
    a, s = hp["auvjax"]["td3"], hp["sbx"]
    k = s["td3_kwargs"]
    return [("actor / critic widths", f"{a['actor_hidden']} / {a['critic_hidden']}",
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
             "not available")]
