"""Where the time of one training chunk of the `paper` preset goes: component timing and the XLA profile.

    taskset -c 1 python experiments/profile_chunk.py [--out experiments/results] [--repeats 3] [--seed 0] [--tiny]
                                                     [--no-trace] [--keep-trace DIR] [--rebuild]

The chunk is `auvjax.trainer.make_trainer(cfg).chunk` of `preset_config("paper")`, as the trainer runs it (its
key of the unrolled threefry, `auvjax/threefry.py`): 64 environments, 2 TD3 updates per vector step, 64x64
networks, the preset's batch, CAPS temporal and spatial terms on, timed past the warm-up: every program starts from
the state after one chunk from `init`, and every key a program gets is of the trainer's threefry. Two independent
methods:

1. Component timing. One jitted `lax.scan` per part, as long as a chunk (cfg.chunk_steps vector steps), with the
   trainer's shapes, dtypes and functions (`env.reset`/`env.step` vmapped over the environments, `buffer_add`,
   `buffer_sample`, `td3_update`, `explore`). Each program runs only its part's code: what `trainer.py` itself does
   in a vector step (its key splits, the reset and warm-up selects, the finite checks, the statistics, the loop) is
   the remainder, whole chunk minus the parts ("glue"; each part's own scan adds loop overhead the chunk pays once,
   so the glue comes out low). Per-step inputs come in as scanned arrays (keys, observations, minibatches sliced
   from a pool sampled from the buffer), so nothing is loop-invariant for XLA to hoist. The TD3 parts come from
   three runs of the real `td3_update`, `updates_per_step` per vector step as in the trainer: policy_delay 10^6
   (critic only), the preset's policy_delay 2 (critic plus the delayed actor and target branch), and the same
   compiled program with caps_temporal = caps_spatial = 0 (traced fields: the CAPS branch is a real `lax.cond`);
   actor+targets = full - critic only, CAPS = full - no CAPS. A cross-cut program makes the step's random draws
   alone. Every program gets a warm-up run, then `--repeats` rounds run each program once in turn (variants back to
   back); the figure is the best process CPU time (`time.process_time`: other jobs on a shared core do not count
   in it), the best wall time beside it; compile times apart.

2. The XLA profile. One chunk under `jax.profiler.trace`; the XSpace it writes (`plugins/profile/*/*.xplane.pb`,
   read with `jax.profiler.ProfileData`; the `trace.json.gz` beside it stops at 1,000,000 events, fewer than one
   chunk has) holds one event per executed XLA:CPU thunk, named after its HLO instruction. Each event's exclusive
   time (minus the events nested in it: a while's or cond's own time is its loop overhead) is joined with the
   compiled chunk's optimised HLO (`compiled.as_text()`): the instruction's opcode and fused computation give an op
   category (dot, elementwise, reduction, RNG, scatter/dynamic-update-slice, gather/dynamic-slice, sort, copies,
   loop overhead), its stack frames (the HLO's StackFrames table) the component that issued it (the innermost
   `auvjax` function: `caps_actions`/`caps_penalty`, the actor branch of `td3_update` with `q1_apply`,
   `buffer_sample`, ...). The profiler's own cost (its `end:` markers, and a per-event cost calibrated on a probe of
   tiny thunks) is taken out before the shares are compared with method 1's. Since td3.py's one batched CAPS pass
   (`caps_actions`) also gives pi(s) for the Q term, the trace counts that forward (and its backward) under `caps`,
   while method 1's CAPS is the batched pass's cost beyond the plain forward: an op cannot be split.

The prototypes of cheaper variants that earlier runs timed beside these (the actor loss before td3.py's
`caps_actions` and `q1_apply`, both adopted; fewer random draws and packed replay rows, not adopted) are in git
history (commit 622c1dc); docs/decisions.md reports them (and the committed profile_chunk.json still holds their rows).

Pin it to one core (other jobs share the machine): `taskset -c 1`. The report names the CPU
(`auvjax.bench.environment`) and the cores the process could run on. The persistent compilation cache is off
(compile times are measured). About 2 to 5 minutes on a 2-core AMD EPYC. Writes profile_chunk.md and profile_chunk.json
to --out (checked writable before any work; of the trace's per-op rows the JSON keeps the largest, `trim_ops`).
--tiny: the `tiny` preset, a smoke test (its numbers mean nothing). --rebuild: measure nothing, rewrite both files
from the JSON already in --out, keeping its provenance.
"""
from __future__ import annotations

import argparse
import glob
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from auvjax import cli, files, report, threefry  # noqa: E402
from auvjax import env as envlib  # noqa: E402
from auvjax.bench import environment  # noqa: E402
from auvjax.buffer import buffer_sample  # noqa: E402
from auvjax.train import preset_config  # noqa: E402
from auvjax.trainer import ACT_DIM, make_trainer  # noqa: E402
from chunk_programs import (  # noqa: E402
    Program, add_program, compile_program, copy_tree, env_program, explore_program, ready, rng_program, run_once,
    same_bits, sample_program, split_keys, time_rounds, update_program)
from xla_profile import CATEGORIES, aggregate, corrected, events_from_xspace, parse_hlo, trim_ops  # noqa: E402

PROG = "python experiments/profile_chunk.py"
NEVER = 10**6  # policy_delay of the critic-only program: the actor branch never runs within a chunk
POOL = 8192  # minibatch pool rows sampled from the buffer, sliced per update
TOP_OPS = 50  # ops kept in the JSON: the largest this many, raw and less the profiler cost (the .md shows 25)

# --- the XLA profile: HLO index, op categories, components ---------------------------------------------------------

COMPONENTS = ("env_step", "env_reset", "exploration", "buffer_add", "buffer_sample", "critic_update",
              "actor_targets", "caps", "trainer_glue", "no_source_info", "unattributed")

def component_of(chain: list) -> str:
    """The part of the vector step that issued an op, from its stack frames (innermost auvjax function wins)."""
    def has(file, test):
        return any(f == file and test(fn) for f, fn, _ in chain)

    if has("td3.py", lambda fn: fn.startswith(("caps_actions", "caps_penalty"))):
        return "caps"
    if has("td3.py", lambda fn: "actor_and_targets" in fn or fn.startswith("q1_apply")):
        return "actor_targets"
    if has("buffer.py", lambda fn: fn == "buffer_sample"):
        return "buffer_sample"
    if has("td3.py", lambda fn: fn.startswith("td3_update")):
        return "critic_update"
    if has("buffer.py", lambda fn: fn == "buffer_add"):
        return "buffer_add"
    if has("td3.py", lambda fn: fn == "explore"):
        return "exploration"
    if has("env.py", lambda fn: fn.split(".")[0] == "reset"):
        return "env_reset"
    if has("env.py", lambda fn: fn.split(".")[0] == "step"):
        return "env_step"
    if any(f == "trainer.py" for f, _, _ in chain):
        return "trainer_glue"
    return "unattributed"


def calibrate_profiler(steps: int = 20000) -> dict:
    """The profiler's cost per recorded thunk, beyond its `end:` markers: a probe scan of 7 tiny thunks per step
    (two 4x4 dots, tanh, sort, cumsum, adds), run untraced (best of 3) and traced; (traced - untraced - markers) /
    events."""
    w = jnp.eye(4) * 0.5

    def probe(x):
        def body(c, _):
            h = jnp.sort(jnp.tanh(c @ w), axis=-1)
            return h @ w.T + jnp.cumsum(h, axis=0), None
        return jax.lax.scan(body, x, None, length=steps)[0]

    x = jnp.ones((4, 4))
    compiled = jax.jit(probe).lower(x).compile()
    prog = Program(compiled, lambda: (x,), steps, None)
    run_once(prog)
    untraced = min(run_once(prog)[1] for _ in range(3))
    tmp = tempfile.mkdtemp(prefix="auvjax-calibrate-")
    try:
        with jax.profiler.trace(tmp):
            traced = run_once(prog)[1]
        agg = aggregate(events_from_xspace(glob.glob(os.path.join(tmp, "plugins", "profile", "*", "*.xplane.pb"))[-1]),
                        parse_hlo(compiled.as_text()), component_of, COMPONENTS)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    events = max(agg["events_all"], 1)
    return {"steps": steps, "events": agg["events_all"], "untraced_cpu_s": untraced, "traced_cpu_s": traced,
            "markers_s": agg["markers_s"], "untraced_us_per_thunk": 1e6 * untraced / events,
            "overhead_per_event_s": max(traced - untraced - agg["markers_s"], 0.0) / events}


# --- the run ---------------------------------------------------------------------------------------------------

def profile_one_chunk(chunk, ref, cfg, hlo_text: str, keep_trace: Path | None) -> dict:
    """Method 2: one chunk from a copy of `ref` under `jax.profiler.trace`, its XSpace aggregated against the
    chunk's HLO; returns the aggregate, the traced chunk's wall and CPU time, and its final agent."""
    tmp = tempfile.mkdtemp(prefix="auvjax-profile-")
    try:
        st = copy_tree(ref)
        ready(st)
        with jax.profiler.trace(tmp):
            wall, cpu = time.perf_counter(), time.process_time()
            st, _ = chunk(st, cfg)
            ready(st)
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            export = time.perf_counter()
        export_s = time.perf_counter() - export
        agent = st.agent
        del st
        xplane = sorted(glob.glob(os.path.join(tmp, "plugins", "profile", "*", "*.xplane.pb")))
        start = time.perf_counter()
        index = parse_hlo(hlo_text)
        agg = aggregate(events_from_xspace(xplane[-1]), index, component_of, COMPONENTS)
        parse_s = time.perf_counter() - start
        if keep_trace is not None:
            shutil.copytree(tmp, keep_trace, dirs_exist_ok=True)
            files.write_text(Path(keep_trace) / "chunk.hlo.txt", hlo_text)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {**agg, "traced_wall_s": wall, "traced_cpu_s": cpu, "export_s": export_s, "parse_s": parse_s,
            "hlo_instructions": len(index.instrs), "final_agent": agent,
            "source": "plugins/profile/*/*.xplane.pb read with jax.profiler.ProfileData (the trace.json.gz beside "
                      "it stops at 1,000,000 events)"}


def chunk_program(trainer, cfg, seed: int, name: str, log) -> tuple[Program, dict, tuple[float, float]]:
    """`trainer.chunk` compiled (its state donated) and run once from `init` on `key(seed)` (the first chunk, with
    the warm-up steps); every later run goes on from the last one's state (`holder["state"]`), and `holder` keeps
    the agent after the next run (`first_agent`, to compare programs bit for bit). Also that first run's (wall s,
    CPU s)."""
    holder = {"state": jax.jit(trainer.init)(jax.random.key(seed), cfg), "first_agent": None}

    def keep(out):
        holder["state"] = out[0]
        if holder["first_agent"] is None:
            holder["first_agent"] = copy_tree(out[0].agent)

    prog = compile_program(trainer.chunk, lambda: (holder["state"], cfg), cfg.chunk_steps, (0,), keep)
    log(f"  compiled {name:<24} {prog.compile_s:5.1f} s")
    first = run_once(prog)
    holder["first_agent"] = None
    return prog, holder, first


def measure(cfg, repeats: int, seed: int, trace: bool, keep_trace: Path | None, log) -> dict:
    """Both methods on `cfg` (see the module docstring); returns the report's data."""
    res: dict = {}
    n_steps, n_envs, n_upd = cfg.chunk_steps, cfg.num_envs, cfg.updates_per_step
    batch, obs_dim = cfg.td3.batch_size, envlib.obs_dim(cfg.env)
    actor_updates = max(n_steps * n_upd // cfg.td3.policy_delay, 1)
    chunk, holder, first_s = chunk_program(make_trainer(cfg), cfg, seed, "chunk", log)
    progs = {"chunk": chunk}
    ref = copy_tree(holder["state"])  # past the warm-up: every later chunk and every component program start here
    res["first_chunk"] = {"wall_s": first_s[0], "cpu_s": first_s[1]}
    hlo_text = progs["chunk"].compiled.as_text()

    # method 1: the parts alone, from the state past the warm-up, on per-step inputs of the trainer's shapes, every
    # key of the trainer's threefry
    keys = iter(jax.random.split(threefry.with_lowering(jax.random.key(seed + 1), cfg.threefry), 16))
    normal = lambda *shape: jax.random.normal(next(keys), shape, jnp.float32)
    obs_seq, next_seq = normal(n_steps, n_envs, obs_dim), normal(n_steps, n_envs, obs_dim)
    act_seq = jnp.clip(0.3 * normal(n_steps, n_envs, ACT_DIM), -1, 1)
    rew_seq, term_seq = -jnp.abs(normal(n_steps, n_envs)), jnp.zeros((n_steps, n_envs))
    valid_seq = jax.random.bernoulli(next(keys), 0.97, (n_steps, n_envs))
    pool = jax.jit(lambda b, k: buffer_sample(b, k, max(POOL, 2 * batch)))(ref.buffer, next(keys))
    upd_keys, step_keys, rng_key = split_keys(next(keys), n_steps, n_upd), split_keys(next(keys), n_steps), next(keys)
    env_keys = (split_keys(next(keys), n_steps, n_envs), split_keys(next(keys), n_steps, n_envs))
    action = act_seq[0]
    td3_never = cfg.td3.replace(policy_delay=NEVER)
    td3_nocaps = cfg.td3.replace(caps_temporal=0.0, caps_spatial=0.0)

    def add(name, fn, make_args, donate=(), steps=n_steps):
        progs[name] = compile_program(fn, make_args, steps, donate)
        log(f"  compiled {name:<24} {progs[name].compile_s:5.1f} s")

    log("compiling the component programs")
    add("env", env_program(cfg), lambda: (ref.env, ref.obs, ref.step, action, *env_keys, cfg))
    add("exploration", explore_program(cfg), lambda: (ref.agent.actor_params, obs_seq, step_keys, cfg))
    add("buffer_add", add_program(cfg), lambda: (copy_tree(ref.buffer), obs_seq, act_seq, rew_seq, next_seq,
                                                 term_seq, valid_seq), donate=(0,))
    add("buffer_sample", sample_program(cfg), lambda: (ref.buffer, upd_keys))
    add("critic_only", update_program(cfg), lambda: (ref.agent, pool, upd_keys, td3_never))
    add("update_full", update_program(cfg), lambda: (ref.agent, pool, upd_keys, cfg.td3))
    # the same compiled program with the CAPS weights (traced fields) at 0: its CAPS `lax.cond` branch never runs
    progs["update_no_caps"] = Program(progs["update_full"].compiled, lambda: (ref.agent, pool, upd_keys, td3_nocaps),
                                      n_steps, None)
    add("rng_calls", rng_program(cfg), lambda: (rng_key, ref.buffer.size))
    log(f"timing: a warm-up run each, then {repeats} rounds of every program in turn")
    rows = time_rounds(progs, repeats, log)
    for name, row in rows.items():
        log(f"  {name:<28} {row['ms_per_step']:8.3f} ms per vector step (CPU; wall {row['wall_ms_per_step']:.3f})")
    res["programs"] = rows
    res["actor_updates_per_chunk"] = actor_updates
    ms = {k: v["ms_per_step"] for k, v in rows.items()}
    parts = {"env (step + reset)": ms["env"], "exploration": ms["exploration"], "buffer_add": ms["buffer_add"],
             "buffer_sample": ms["buffer_sample"], "critic_update": ms["critic_only"],
             "actor_targets (excl. CAPS)": ms["update_no_caps"] - ms["critic_only"],
             "caps": ms["update_full"] - ms["update_no_caps"]}
    whole = ms["chunk"]
    res["parts_sum_ms_per_step"] = sum(parts.values())
    parts["glue (chunk - parts)"] = whole - res["parts_sum_ms_per_step"]
    res["components_ms_per_step"] = parts
    res["whole_ms_per_step"] = whole
    res["per_update_ms"] = {"critic_update": ms["critic_only"] / n_upd,
                            "actor_targets_incl_caps": (ms["update_full"] - ms["critic_only"]) * n_steps
                            / actor_updates,
                            "caps": (ms["update_full"] - ms["update_no_caps"]) * n_steps / actor_updates}

    # method 2: one chunk under the profiler (after the timing: its export holds millions of events in memory)
    if trace:
        log("tracing one chunk (the export of its millions of events takes a while)")
        tr = profile_one_chunk(progs["chunk"].compiled, ref, cfg, hlo_text, keep_trace)
        tr["same_bits_as_untraced"] = same_bits(tr.pop("final_agent"), holder["first_agent"])
        tr["untraced_cpu_s"] = rows["chunk"]["best_cpu_s"]
        # the profiler's cost per recorded event, beyond its own `end:` markers, from a probe of tiny thunks
        tr["calibration"] = calibrate_profiler()
        tr["overhead_per_event_s"] = tr["calibration"]["overhead_per_event_s"]
        res["trace"] = tr
        log(f"trace: traced chunk {tr['traced_wall_s']:.2f} s wall / {tr['traced_cpu_s']:.2f} s CPU, "
            f"{tr['events']} op events, export {tr['export_s']:.1f} s, parse {tr['parse_s']:.1f} s")
    return res


# --- the report ------------------------------------------------------------------------------------------------

# method 1's parts and the trace's components they match
MATCH = {"env (step + reset)": ("env_step", "env_reset"), "exploration": ("exploration",),
         "buffer_add": ("buffer_add",), "buffer_sample": ("buffer_sample",), "critic_update": ("critic_update",),
         "actor_targets (excl. CAPS)": ("actor_targets",), "caps": ("caps",),
         "glue (chunk - parts)": ("trainer_glue", "no_source_info", "unattributed")}


def cross_check(res: dict) -> dict:
    """Per part: method 1's share of the chunk against the trace's share (less the profiler's cost, and raw), and
    the largest gap in percentage points."""
    tr, fixed = res["trace"], corrected(res["trace"])
    raw_total = tr["total_s"] - tr["markers_s"]
    raw = dict(tr["by_component"])
    raw["unattributed"] -= tr["markers_s"]
    whole, rows = res["whole_ms_per_step"], {}
    for part, ms in res["components_ms_per_step"].items():
        share = sum(fixed["by_component"][c] for c in MATCH[part]) / fixed["total_s"]
        rows[part] = {"method1_ms": ms, "method1_share": ms / whole, "trace_share": share,
                      "trace_share_raw": sum(raw[c] for c in MATCH[part]) / raw_total,
                      "trace_ms_scaled": share * whole, "gap_points": 100 * (ms / whole - share)}
    return {"rows": rows, "max_abs_gap_points": max(abs(r["gap_points"]) for r in rows.values()),
            "corrected_total_s": fixed["total_s"], "untraced_cpu_s": res["programs"]["chunk"]["best_cpu_s"]}


def _num(x) -> str:
    return "n/a" if x is None else f"{x:.2f}"


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def markdown(rep: dict) -> str:
    """The report as Markdown."""
    res, env, cfgd = rep["results"], rep["environment"], rep["config"]
    pr, whole = res["programs"], res["whole_ms_per_step"]
    lines = report.header(
        "Where the time of one training chunk goes", rep["command"],
        f"{rep['wall_s']:.0f} s wall. {rep['preset_note']} td3.py's actor loss: {rep['td3_actor_loss']}.",
        prov=rep.get(report.KEY))
    lines += report.paragraph(
        f"Machine: {env['cpu_model']} ({env['cpu_count']} CPUs); the process ran on core(s) {rep['affinity']} "
        f"(`taskset`); JAX {env['jax']} on {env['backend']}; load average {_num(env['load_avg_1min_start'])} at the "
        f"start, {_num(env['load_avg_1min_end'])} at the end (the machine is shared). Every time is the best of "
        f"{rep['repeats']} runs, after a warm-up run, of the process's CPU time (what other jobs on the core do not "
        "count in); the best wall times are beside them. Ratios matter, absolute times do not.")
    lines += report.paragraph(
        f"Config: {cfgd['num_envs']} environments, {cfgd['updates_per_step']} TD3 updates per vector step, actor "
        f"{cfgd['actor_hidden']} / critic {cfgd['critic_hidden']}, batch {cfgd['batch_size']}, policy delay "
        f"{cfgd['policy_delay']}, CAPS temporal {cfgd['caps_temporal']} / spatial {cfgd['caps_spatial']}, "
        + ("" if "actor_q" not in cfgd else f"actor_q {cfgd['actor_q']}, target_update {cfgd['target_update']}, "
           f"critic LayerNorm {cfgd['critic_layer_norm']}, ")
        + f"obs_dim {cfgd['obs_dim']}, buffer {cfgd['buffer_size']:,}, {cfgd['dtype']}. A chunk is "
        f"{cfgd['chunk_steps']} vector steps ({cfgd['chunk_steps'] * cfgd['num_envs']:,} env steps, "
        f"{cfgd['chunk_steps'] * cfgd['updates_per_step']:,} critic and {res['actor_updates_per_chunk']:,} actor "
        "updates), timed past the warm-up (from the state after the first chunk).")
    prog_of = {"env (step + reset)": "env", "exploration": "exploration", "buffer_add": "buffer_add",
               "buffer_sample": "buffer_sample", "critic_update": "critic_only"}
    wall_of = {"actor_targets (excl. CAPS)": pr["update_no_caps"]["wall_ms_per_step"]
               - pr["critic_only"]["wall_ms_per_step"],
               "caps": pr["update_full"]["wall_ms_per_step"] - pr["update_no_caps"]["wall_ms_per_step"]}
    rows = []
    for part, ms in res["components_ms_per_step"].items():
        if part.startswith("glue"):
            continue
        p = pr.get(prog_of.get(part, ""), {})
        comp = "" if p.get("compile_s") is None else f"{p['compile_s']:.1f}"
        rows.append([part, f"{ms:.3f}", _pct(ms / whole), f"{p.get('wall_ms_per_step', wall_of.get(part)):.3f}", comp])
    glue, r = res["components_ms_per_step"]["glue (chunk - parts)"], pr["rng_calls"]
    rows += [["**sum of the parts**", f"{res['parts_sum_ms_per_step']:.3f}",
              _pct(res["parts_sum_ms_per_step"] / whole), "", ""],
             ["glue (whole - parts: trainer.py's key splits, selects, finite checks, statistics, loop)", f"{glue:.3f}",
              _pct(glue / whole), "", ""],
             ["**whole chunk**", f"{whole:.3f}", "100%", f"{pr['chunk']['wall_ms_per_step']:.3f}",
              f"{pr['chunk']['compile_s']:.1f}"],
             ["*cross-cut, inside the parts above: the step's random draws alone*", f"{r['ms_per_step']:.3f}",
              _pct(r["ms_per_step"] / whole), f"{r['wall_ms_per_step']:.3f}", f"{r['compile_s']:.1f}"]]
    lines += [f"## 1. Component timing: each part alone, a jitted scan of {cfgd['chunk_steps']} vector steps", ""]
    lines += report.table(["part", "ms per vector step (CPU)", "share of the chunk", "wall ms per vector step",
                           "compile s"], rows) + [""]
    lines += report.paragraph(
        f"The whole chunk: {pr['chunk']['best_cpu_s']:.2f} s CPU (best of "
        f"{', '.join(f'{t:.2f}' for t in pr['chunk']['cpu_s'])}), {pr['chunk']['best_wall_s']:.2f} s wall; "
        f"the first chunk from `init` (its {cfgd['warmup_steps']} warm-up steps without updates) "
        f"{res['first_chunk']['cpu_s']:.2f} s CPU. The TD3 rows come from three runs of the real "
        f"`td3_update`, {cfgd['updates_per_step']} per vector step: critic only (policy_delay 10^6) "
        f"{pr['critic_only']['ms_per_step']:.3f}, as in training (policy_delay {cfgd['policy_delay']}) "
        f"{pr['update_full']['ms_per_step']:.3f}, the same compiled program with the CAPS weights at 0 "
        f"{pr['update_no_caps']['ms_per_step']:.3f} ms per vector step; actor+targets = second - first, CAPS "
        f"= second - third. Per update: critic {res['per_update_ms']['critic_update']:.3f} ms; per actor "
        f"update the actor+targets branch {res['per_update_ms']['actor_targets_incl_caps']:.3f} ms, of which "
        f"CAPS {res['per_update_ms']['caps']:.3f} ms.")
    if res.get("trace") is not None:
        lines += _trace_section(rep)
    lines += ["## What it says", ""] + [f"- {t}" for t in rep["findings"]]
    return report.document(lines)


def _trace_section(rep: dict) -> list[str]:
    """Section 2 of the report: the XLA profile's categories, components, the two methods side by side, top ops."""
    res, cfgd = rep["results"], rep["config"]
    tr, pr = res["trace"], res["programs"]
    cc, fixed, cal = rep["cross_check"], corrected(tr), tr["calibration"]
    total, steps = fixed["total_s"], cfgd["chunk_steps"]
    lines = ["## 2. The XLA profile of one chunk", ""] + report.paragraph(
        f"One chunk from the same state under `jax.profiler.trace` ({tr['source']}): "
        f"{tr['traced_cpu_s']:.2f} s CPU traced against {pr['chunk']['best_cpu_s']:.2f} s untraced; same bits "
        f"as untraced: {tr['same_bits_as_untraced']}. {tr['events']:,} XLA:CPU thunks ran "
        f"({tr['events'] / steps:.0f} per vector step), each one event named after its HLO instruction, "
        f"matched to the compiled chunk's HLO ({tr['hlo_instructions']:,} instructions; the "
        f"{tr['unmatched_events']:,} other events, the Python and PjRt spans around the run, dropped). Times are "
        "exclusive (a while's or cond's own time is its loop overhead). The profiler's cost is taken out: its "
        f"`end:` marker events ({tr['markers_s']:.2f} s), then {1e6 * tr['overhead_per_event_s']:.2f} us per "
        f"recorded event (calibrated on a probe of {cal['events']:,} tiny thunks, "
        f"{cal['untraced_us_per_thunk']:.2f} us each untraced: {cal['traced_cpu_s']:.3f} s traced against "
        f"{cal['untraced_cpu_s']:.3f} s), then one factor x{fixed['scale']:.2f} that brings the total to the "
        "untraced chunk's (the traced run is slower across the board). Shares depend on the per-event cost "
        "only; categories of many tiny thunks (RNG, copies, loop overhead) are the uncertain ones: raw they are "
        "overstated, corrected perhaps understated (method 1 measures the RNG directly). Export of the trace "
        f"{tr['export_s']:.0f} s, parsing {tr['parse_s']:.0f} s.")
    raw_total = tr["total_s"] - tr["markers_s"]
    lines += report.table(
        ["op category", "s (raw, traced)", "s (less profiler cost)", "share", "share, raw", "events per vector step"],
        [[cat, f"{tr['by_category'][cat]:.3f}", f"{fixed['by_category'][cat]:.3f}",
          _pct(fixed["by_category"][cat] / total), _pct(tr["by_category"][cat] / raw_total),
          f"{tr['events_by_category'][cat] / steps:.0f}"] for cat in CATEGORIES if cat != "profiler markers"])
    lines += [""] + report.paragraph(
        "By component: the innermost auvjax function in the op's stack frames (the HLO's StackFrames table); "
        "`no_source_info`: ops XLA made without metadata (loop-carry copies, a few small dots and reductions of the "
        "update loop); `unattributed`: the top-level executor. Since td3.py's `caps_actions` (suggestion 1), the Q "
        "term's actor forward is part of the one batched CAPS pass, so there `caps` holds it too, while method 1's "
        "CAPS is only that pass's cost beyond the plain forward.")

    def component_row(c):
        t = fixed["by_component"][c]
        cats = sorted(((v, k) for k, v in fixed["component_x_category"][c].items()), reverse=True)[:3]
        return [c, f"{t:.3f}", _pct(t / total), ", ".join(f"{k} {_pct(v / total)}" for v, k in cats if v > 0)]

    lines += report.table(["component", "s (less profiler cost)", "share", "its largest categories"],
                          map(component_row, COMPONENTS))
    lines += ["", "### The two methods side by side", ""] + report.table(
        ["part", "method 1 ms per step", "method 1 share", "trace share", "trace share, raw", "gap (points)"],
        [[part, f"{r['method1_ms']:.3f}", _pct(r["method1_share"]), _pct(r["trace_share"]),
          _pct(r["trace_share_raw"]), f"{r['gap_points']:+.1f}"] for part, r in cc["rows"].items()])
    lines += [""] + report.paragraph(
        f"Largest gap: {cc['max_abs_gap_points']:.1f} percentage points; the trace's corrected total "
        f"{cc['corrected_total_s']:.2f} s against the untraced chunk's {cc['untraced_cpu_s']:.2f} s CPU.")
    lines += ["### Top ops (less the profiler cost)", ""] + report.table(
        ["op", "category", "component", "calls", "us per call", "share", "shape", "source"],
        [[f"`{o['name']}`", o["category"], o["component"], o["count"], f"{1e6 * o['exclusive_s'] / o['count']:.1f}",
          _pct(o["exclusive_s"] / total), f"`{o['shape']}`", o["source"]] for o in fixed["ops"][:25]])
    return lines + [""]


def findings(rep: dict) -> list:
    """Plain-words conclusions, each computed from the numbers."""
    res = rep["results"]
    whole, parts = res["whole_ms_per_step"], res["components_ms_per_step"]
    share = lambda *names: sum(parts[n] for n in names) / whole
    nets = share("exploration", "critic_update", "actor_targets (excl. CAPS)", "caps")
    per = res["per_update_ms"]
    rest = per["actor_targets_incl_caps"] - per["caps"]
    cfgd = rep["config"]
    macs = lambda widths: sum(a * b for a, b in zip(widths[:-1], widths[1:]))
    pi = macs([cfgd["obs_dim"], *cfgd["actor_hidden"], ACT_DIM])
    q = macs([cfgd["obs_dim"] + ACT_DIM, *cfgd["critic_hidden"], 1])
    critic_flops = 2.0 * cfgd["batch_size"] * (pi + 8 * q)  # target actor and twins forward, twins forward+backward
    out = [f"Per vector step {whole:.2f} ms CPU. The networks (the {rep['config']['updates_per_step']} critic "
           f"updates, the delayed actor+targets branch with CAPS, exploration) take {_pct(nets)}; the simulator "
           f"(the {rep['config']['num_envs']} vmapped env steps, observe and reward, and the resets) "
           f"{_pct(share('env (step + reset)'))}; the replay buffer (add + sample) "
           f"{_pct(share('buffer_add', 'buffer_sample'))}; the trainer's own glue {_pct(share('glue (chunk - parts)'))}"
           " (component timing).",
           f"The critic updates are {_pct(share('critic_update'))} of the chunk ({per['critic_update']:.3f} ms each), "
           f"the actor+targets branch without CAPS {_pct(share('actor_targets (excl. CAPS)'))} and the CAPS terms "
           f"{_pct(share('caps'))}: CAPS costs {per['caps']:.3f} ms per actor update, "
           f"{per['caps'] / rest:.1f}x the rest of that branch ({rest:.3f} ms). A critic update's matmuls are "
           f"{critic_flops / 1e6:.1f} MFLOP (backward counted as twice the forward): "
           f"{critic_flops / per['critic_update'] / 1e6:.0f} GFLOP/s achieved on one core, small K = "
           f"{cfgd['critic_hidden'][0]} matmuls with a batch of {cfgd['batch_size']}." if rest > 0 else
           f"The critic updates are {_pct(share('critic_update'))} of the chunk, CAPS {_pct(share('caps'))}.",
           f"The parts alone sum to {res['parts_sum_ms_per_step']:.2f} ms, {_pct(res['parts_sum_ms_per_step'] / whole)} "
           "of the whole chunk."]
    tr = res.get("trace")
    if tr is not None:
        fixed = corrected(tr)
        cat = lambda c: fixed["by_category"][c] / fixed["total_s"]
        comp = lambda *cs: sum(fixed["by_component"][c] for c in cs) / fixed["total_s"]
        out.append(f"The profile agrees: the simulator is {_pct(comp('env_step', 'env_reset'))} of the traced chunk, "
                   f"the networks {_pct(comp('exploration', 'critic_update', 'actor_targets', 'caps'))} (CAPS "
                   f"{_pct(comp('caps'))}); largest gap to the component timing "
                   f"{rep['cross_check']['max_abs_gap_points']:.1f} percentage points per part.")
        top, n_dots = fixed["ops"][0], sum(o["category"] == "dot (matmul)" for o in fixed["ops"][:25])
        out.append(f"The largest single op is `{top['name']}` ({top['category']}, {top['component']}, "
                   f"`{top['shape']}`, {1e6 * top['exclusive_s'] / top['count']:.0f} us per call, "
                   f"{_pct(top['exclusive_s'] / fixed['total_s'])} of the chunk); {n_dots} of the top 25 ops are "
                   "matmuls.")
        out.append(f"By op: matmuls {_pct(cat('dot (matmul)'))}, elementwise fusions {_pct(cat('elementwise fusion'))}, "
                   f"RNG {_pct(cat('RNG (threefry)'))} (the threefry hash and the draws' own arithmetic), "
                   f"loop/cond/executor overhead {_pct(cat('loop/cond/executor overhead'))}, copies "
                   f"{_pct(cat('copy/transpose/concat'))}, reductions {_pct(cat('reduction'))}, buffer reads "
                   f"{_pct(cat('gather/dynamic-slice (reads)'))} and writes {_pct(cat('scatter/DUS (buffer writes)'))}. "
                   f"{tr['events'] / rep['config']['chunk_steps']:.0f} thunks run per vector step, "
                   f"{1e6 * fixed['total_s'] / max(tr['events'], 1):.1f} us each on average: with "
                   f"{'x'.join(map(str, cfgd['critic_hidden']))} networks and batch {cfgd['batch_size']} the time is "
                   "many small ops, so what costs is their number as much as their size.")
    return out


def parse(argv) -> argparse.Namespace:
    """Command-line options."""
    p = cli.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--out", default="experiments/results",
                   help="output folder, checked writable before any work [experiments/results]")
    p.add_argument("--repeats", type=cli.bounded(int, 1, 100), default=3, help="timed runs per program, best kept [3]")
    p.add_argument("--seed", type=cli.bounded(int, 0, 2**31 - 1), default=0, help="PRNG seed [0]")
    p.add_argument("--tiny", action="store_true", help="the tiny preset: a smoke test, its numbers mean nothing")
    p.add_argument("--no-trace", action="store_true", help="skip method 2 (the profiler trace)")
    p.add_argument("--rebuild", action="store_true",
                   help="measure nothing: rebuild profile_chunk.md and the JSON's derived parts (cross-check, "
                        "findings) from the profile_chunk.json already in --out, keeping its provenance")
    p.add_argument("--keep-trace", default=None, metavar="DIR",
                   help="also keep the profiler's output (xplane.pb, trace.json.gz) and the chunk's HLO in DIR")
    return p.parse_args(argv)


def main(argv=None) -> int:
    """Run both methods, write profile_chunk.md and .json."""
    args = parse(sys.argv[1:] if argv is None else argv)
    out = cli.output_dir(PROG, "--out", args.out)
    if args.rebuild:
        try:
            rep = files.read_json(out / "profile_chunk.json")
        except (OSError, files.FileFormatError) as err:
            cli.fail(PROG, f"argument --rebuild: {err}")
        try:
            return write_report(rep, out, print)
        except KeyError as err:
            cli.fail(PROG, f"argument --rebuild: {out / 'profile_chunk.json'} lacks {err} (written by an older version "
                           "of this script: rerun it without --rebuild)")
    keep = None if args.keep_trace is None else cli.output_dir(PROG, "--keep-trace", args.keep_trace)
    cli.use_compile_cache("off", PROG)
    wall = time.perf_counter()
    load = os.getloadavg()[0]
    affinity = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    if affinity is not None and len(affinity) > 1:
        print(f"{PROG}: note: not pinned to one core ({affinity}); run it under `taskset -c 1`", file=sys.stderr)
    cfg = preset_config("tiny" if args.tiny else "paper")
    log = lambda msg: print(msg, flush=True)
    log(f"profile of one `{'tiny' if args.tiny else 'paper'}` chunk on cores {affinity}")
    res = measure(cfg, args.repeats, args.seed, not args.no_trace, keep, log)
    td3 = cfg.td3
    rep = {"command": " ".join(["python", os.path.relpath(sys.argv[0]) if argv is None else PROG.split()[-1],
                                *(sys.argv[1:] if argv is None else argv)]),
           "environment": environment(load), "affinity": affinity, "repeats": args.repeats,
           "preset_note": "The `tiny` preset: a smoke test, the numbers mean nothing." if args.tiny else
           "The `paper` preset (`preset_config(\"paper\")`), as the trainer runs it (`threefry` unrolled).",
           "config": {"preset": "tiny" if args.tiny else "paper", "num_envs": cfg.num_envs,
                      "updates_per_step": cfg.updates_per_step, "actor_hidden": list(td3.actor_hidden),
                      "critic_hidden": list(td3.critic_hidden), "batch_size": td3.batch_size,
                      "policy_delay": td3.policy_delay, "caps_temporal": td3.caps_temporal,
                      "caps_spatial": td3.caps_spatial, "obs_dim": envlib.obs_dim(cfg.env),
                      "buffer_size": cfg.buffer_size, "chunk_steps": cfg.chunk_steps,
                      "warmup_steps": cfg.warmup_steps, "dtype": cfg.env.sim.dtype, "actor_q": td3.actor_q,
                      "target_update": td3.target_update, "critic_layer_norm": td3.critic_layer_norm},
           "td3_actor_loss": "pi(s) and the CAPS terms from one batched actor pass (`caps_actions`), Q1 alone "
                             "(`q1_apply`) when actor_q is q1 (suggestions 1 and 2 of the first run, adopted)",
           "results": res}
    rep["wall_s"] = time.perf_counter() - wall
    return write_report(rep, out, log)


def write_report(rep: dict, out: Path, log) -> int:
    """Add the derived parts (cross-check, findings) to `rep` and write the .json and .md."""
    res = rep["results"]
    if "trace" in res:
        trim_ops(res["trace"], TOP_OPS)
        rep["cross_check"] = cross_check(res)
    rep.pop("opportunities", None)  # the prototypes' rows of an older JSON (the prototypes are in git history)
    rep["findings"] = findings(rep)
    with cli.writing(PROG, "--out", out):
        report.write(out / "profile_chunk.json", rep, markdown, prov=rep.get(report.KEY))  # a rebuild keeps its own
    log("\n".join(rep["findings"]))
    log(f"wrote {out / 'profile_chunk.md'} and {out / 'profile_chunk.json'} (measured in {rep['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
