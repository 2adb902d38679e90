"""Where the time of one training chunk of the `paper` preset goes: component timing and the XLA profile.

    taskset -c 1 python experiments/profile_chunk.py [--out experiments/results] [--repeats 3] [--seed 0] [--tiny]
                                                     [--no-trace] [--no-prototypes] [--keep-trace DIR] [--rebuild]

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

Variants timed side by side the same way. The actor loss: the pre-change formulation (`actor_loss_before`, the
one replica kept: the Q term's actor forward plus three separate CAPS forwards, both critics with Q2 dropped)
against td3.py's own `caps_actions` (one batched actor pass over s, s' and s + sigma eps) with both critics, and
with `q1_apply` (Q1 alone): the actor loss `td3_update` now computes (`actor_loss_after`; suggestions 1 and 2 of
the first run, adopted). The draws made in fewer calls, and the chunk with one packed replay row per transition
(local prototypes: nothing under auvjax/ changes).

Pin it to one core (other jobs share the machine): `taskset -c 1`. The report names the CPU
(`auvjax.bench.environment`) and the cores the process could run on. The persistent compilation cache is off
(compile times are measured). About 2 to 5 minutes on a 2-core AMD EPYC. Writes profile_chunk.md and profile_chunk.json
to --out (checked writable before any work; of the trace's per-op rows the JSON keeps the largest, `trim_ops`).
--tiny: the `tiny` preset, a smoke test (its numbers mean nothing). --rebuild: measure nothing, rewrite both files
from the JSON already in --out.
"""
from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from flax import struct  # noqa: E402

from auvjax import cli, files, report, threefry  # noqa: E402
from auvjax import trainer as trainerlib  # noqa: E402
from auvjax import env as envlib  # noqa: E402
from auvjax.bench import environment  # noqa: E402
from auvjax.buffer import ReplayBuffer, Transition, buffer_add, buffer_sample  # noqa: E402
from auvjax.networks import DoubleCritic  # noqa: E402
from auvjax.td3 import caps_actions, explore, policy_apply, q1_apply, td3_update  # noqa: E402
from auvjax.train import preset_config  # noqa: E402
from auvjax.trainer import ACT_DIM, make_trainer  # noqa: E402

PROG = "python experiments/profile_chunk.py"
NEVER = 10**6  # policy_delay of the critic-only program: the actor branch never runs within a chunk
POOL = 8192  # minibatch pool rows sampled from the buffer, sliced per update
TOP_OPS = 50  # ops kept in the JSON: the largest this many, raw and less the profiler cost (the .md shows 25)

# --- the XLA profile: HLO index, op categories, components ---------------------------------------------------------

CATEGORIES = ("dot (matmul)", "elementwise fusion", "reduction", "RNG (threefry)", "scatter/DUS (buffer writes)",
              "gather/dynamic-slice (reads)", "sort", "copy/transpose/concat", "loop/cond/executor overhead",
              "profiler markers", "other")
COMPONENTS = ("env_step", "env_reset", "exploration", "buffer_add", "buffer_sample", "critic_update",
              "actor_targets", "caps", "trainer_glue", "no_source_info", "unattributed")
RNG_MARKERS = ("threefry", "random_bits", "random_split", "random_fold_in", "jit(_uniform)", "jit(_normal",
               "jit(_randint)", "jit(_truncated_normal)", "random_wrap", "random_unwrap", "rng_bit_generator")
UNROLLED_HASH = "threefry2x32_unrolled"  # the JAX name scope of auvjax/threefry.py's hash (fused into its consumers)
MOVES = {"parameter", "constant", "copy", "transpose", "bitcast", "reshape", "broadcast", "slice", "concatenate",
         "pad", "tuple", "get-tuple-element", "iota", "reverse"}
EXECUTOR = "ThunkExecutor::Execute"
_INSTR = re.compile(r"^\s+(?:ROOT )?%([^\s=]+) = (.*)$")
_COMP = re.compile(r"^(?:ENTRY )?%([^\s(]+) .*\{\s*$")
_OPCODE = re.compile(r"([a-z][a-z0-9\-]*)\(")


@dataclass
class Instr:
    """One HLO instruction of the optimised module: what a profiler event with its name executed."""

    name: str
    opcode: str
    shape: str
    kind: str
    calls: tuple
    op_name: str
    frame: int
    ynn: bool
    computation: str = ""


@dataclass
class HloIndex:
    """The optimised HLO of one module: instructions by name, opcodes per computation, resolved stack frames."""

    instrs: dict
    comp_opcodes: dict
    frames: dict  # frame id -> ((file basename, function, line), parent id or 0)
    callers: dict  # computation -> the instruction that calls it (a while, conditional, fusion, sort, ...)
    members: dict  # computation -> names of its instructions

    def source_of(self, ins: Instr) -> Instr | None:
        """The instruction whose metadata (JAX op name, stack frame) describes `ins`: itself; for a fusion without
        metadata, its first fused instruction with some; for an op XLA inserted inside a threefry loop (the loop's
        carry copies), that loop; else None (no source information)."""
        if ins.op_name or ins.frame:
            return ins
        for comp in ins.calls if ins.opcode == "fusion" else ():
            for name in self.members.get(comp, ()):
                inner = self.instrs[name]
                if inner.op_name or inner.frame:
                    return inner
        caller, seen = ins, set()
        while caller.computation in self.callers and caller.name not in seen:
            seen.add(caller.name)
            caller = self.instrs[self.callers[caller.computation]]
            if caller.op_name or caller.frame:
                return caller if any(m in caller.op_name for m in RNG_MARKERS) else None
        return None


def _split_type(rest: str) -> tuple[str, str]:
    """('shape', 'opcode(...)...') from the text after '= ' of an instruction line (tuple shapes nest)."""
    if rest.startswith("("):
        depth = 0
        for i, ch in enumerate(rest):
            depth += (ch == "(") - (ch == ")")
            if depth == 0:
                return rest[:i + 1], rest[i + 1:].lstrip()
    head, _, tail = rest.partition(" ")
    return head, tail


def _attr(pattern: str, text: str, default=""):
    m = re.search(pattern, text)
    return m.group(1) if m else default


def parse_hlo(text: str) -> HloIndex:
    """Index the text of an optimised HLO module (`compiled.as_text()`): instructions, computations, stack frames."""
    tables = {name: {} for name in ("FileNames", "FunctionNames", "FileLocations", "StackFrames")}
    instrs, comp_opcodes, table, comp = {}, collections.defaultdict(set), None, None
    for line in text.splitlines():
        if line in tables:
            table = line
            continue
        if table is not None:
            if not line.strip():
                table = None
            else:
                key, _, value = line.partition(" ")
                tables[table][int(key)] = value
            continue
        m = _COMP.match(line)
        if m:
            comp = m.group(1)
            continue
        m = _INSTR.match(line)
        if not m:
            continue
        name, rest = m.groups()
        shape, tail = _split_type(rest)
        op = _OPCODE.match(tail)
        opcode = op.group(1) if op else "unknown"
        calls = tuple(re.findall(r"(?:calls|to_apply|body|condition)=%([^\s,}]+)", tail))
        calls += tuple(c.strip().lstrip("%") for g in re.findall(r"branch_computations=\{([^}]*)\}", tail)
                       for c in g.split(","))
        instrs[name] = Instr(name, opcode, shape, _attr(r"kind=(k\w+)", tail), calls,
                             _attr(r'op_name="([^"]*)"', tail), int(_attr(r"stack_frame_id=(\d+)", tail, "0")),
                             "__ynn_fusion" in tail, comp or "")
        if comp is not None:
            comp_opcodes[comp].add(opcode)
            comp_opcodes[comp].update(f"calls:{c}" for c in calls)
    files_ = {k: v.strip('"').rsplit("/", 1)[-1] for k, v in tables["FileNames"].items()}
    funcs = {k: v.strip('"') for k, v in tables["FunctionNames"].items()}
    num = lambda key, text: int(_attr(key + r"=(\d+)", text, "0"))
    locs = {k: (files_.get(num("file_name_id", v), "?"), funcs.get(num("function_name_id", v), "?"), num("line", v))
            for k, v in tables["FileLocations"].items()}
    # the text prints a frame's parent as (parent id + 1): 1 is a root, p > 1 is frame p - 1
    frames = {k: (locs.get(num("file_location_id", v), ("?", "?", 0)), num("parent_frame_id", v) - 1)
              for k, v in tables["StackFrames"].items()}
    callers, members = {}, collections.defaultdict(list)
    for ins in instrs.values():
        members[ins.computation].append(ins.name)
        for c in ins.calls:
            callers.setdefault(c, ins.name)
    return HloIndex(instrs, dict(comp_opcodes), frames, callers, dict(members))


def frame_chain(index: HloIndex, frame: int) -> list:
    """(file, function, line) from the innermost frame outwards."""
    chain, seen = [], set()
    while frame in index.frames and frame not in seen:
        seen.add(frame)
        loc, parent = index.frames[frame]
        chain.append(loc)
        if parent < 1 or parent == frame:
            break
        frame = parent
    return chain


def _fused_opcodes(index: HloIndex, comps: tuple, depth: int = 0) -> set:
    ops = set()
    for comp in comps:
        for op in index.comp_opcodes.get(comp, ()):
            if op.startswith("calls:"):
                if depth < 4:
                    ops |= _fused_opcodes(index, (op[6:],), depth + 1)
            else:
                ops.add(op)
    return ops


def op_category(index: HloIndex, ins: Instr) -> str:
    """The op category of one instruction: RNG by its JAX op name (or its caller's, for an op XLA inserted into a
    threefry loop), or for a fusion holding auvjax/threefry.py's unrolled hash (named UNROLLED_HASH), then by opcode
    and fused computation."""
    src = index.source_of(ins)
    fused = (index.instrs[n] for c in (ins.calls if ins.opcode == "fusion" else ()) for n in index.members.get(c, ()))
    if (src is not None and any(m in src.op_name for m in RNG_MARKERS)) or ins.opcode == "rng-bit-generator" \
            or any(UNROLLED_HASH in i.op_name for i in fused):
        return "RNG (threefry)"
    if ins.opcode in ("while", "conditional", "call"):
        return "loop/cond/executor overhead"
    ops = {ins.opcode} | (_fused_opcodes(index, ins.calls) if ins.opcode == "fusion" else set())
    if ins.ynn or ops & {"dot", "convolution"}:
        return "dot (matmul)"
    if ops & {"scatter", "dynamic-update-slice"}:
        return "scatter/DUS (buffer writes)"
    if ops & {"gather", "dynamic-slice"}:
        return "gather/dynamic-slice (reads)"
    if "sort" in ops:
        return "sort"
    if ops & {"reduce", "reduce-window"}:
        return "reduction"
    if ops <= MOVES | {"fusion"}:
        return "copy/transpose/concat"
    if ins.opcode in ("custom-call", "infeed", "outfeed", "after-all", "partition-id", "replica-id"):
        return "other"
    return "elementwise fusion"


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


def exclusive_events(events):
    """Per (line, name, start_ns, dur_ns) event in start order within each line, (name, exclusive_ns, parent name).

    Events nest (a while's body thunks lie inside it); an event's exclusive time is its duration minus its direct
    children's. Yielded when an event closes, so the caller can stream millions of them."""
    stacks = {}
    for line, name, start, dur in events:
        stack = stacks.setdefault(line, [])
        while stack and stack[-1][1] <= start:
            n, _, excl, _ = stack.pop()
            yield n, excl, stack[-1][0] if stack else None
        if stack:
            stack[-1][2] -= dur
        stack.append([name, start + dur, dur, None])
    for stack in stacks.values():
        while stack:
            n, _, excl, _ = stack.pop()
            yield n, excl, stack[-1][0] if stack else None


def aggregate(events, index: HloIndex) -> dict:
    """Exclusive time and event count per op category, per component, per (component, category) and per
    instruction; the profiler's own `end:` markers apart. Only the module's thunks, their executors and markers
    count: other events (the Python and PjRt spans around an execution) are dropped before the nesting is worked
    out, and counted as `unmatched`."""
    by_op = collections.defaultdict(lambda: [0, 0])  # name -> [exclusive ns, count]
    markers, markers_n = 0, 0
    unmatched = collections.Counter()
    parents = collections.defaultdict(lambda: [0, 0])  # executor time and count by parent instruction

    def ours(stream):
        for ev in stream:
            name = ev[1]
            if name in index.instrs or name == EXECUTOR or name.startswith("end: "):
                yield ev
            else:
                unmatched[name] += 1

    for name, excl, parent in exclusive_events(ours(events)):
        if name.startswith("end: "):
            markers += excl
            markers_n += 1
        elif name == EXECUTOR:
            parents[parent][0] += excl
            parents[parent][1] += 1
        else:
            by_op[name][0] += excl
            by_op[name][1] += 1
    comp_cache = {}

    def comp(name):
        if name not in comp_cache:
            ins = index.instrs.get(name)
            src = None if ins is None else index.source_of(ins)
            comp_cache[name] = ("unattributed" if ins is None else "no_source_info" if src is None
                                else component_of(frame_chain(index, src.frame)))
        return comp_cache[name]

    cross, cross_n, ops = collections.Counter(), collections.Counter(), []
    for name, (excl, n) in by_op.items():
        ins = index.instrs[name]
        cat, cmp_ = op_category(index, ins), comp(name)
        cross[(cmp_, cat)] += excl
        cross_n[(cmp_, cat)] += n
        meta = index.source_of(ins)
        chain = [] if meta is None else frame_chain(index, meta.frame)
        where = next((f"{f}:{fn}:{ln}" for f, fn, ln in chain if f != "linear.py"), "")
        ops.append({"name": name, "exclusive_s": excl / 1e9, "count": n, "us_per_call": excl / n / 1e3,
                    "category": cat, "component": cmp_, "shape": ins.shape[:60], "source": where,
                    "op_name": meta.op_name.rsplit("/", 1)[-1] if meta is not None else ""})
    for parent, (excl, n) in parents.items():  # a thunk sequence's own time: its loop's (or branch's) overhead
        ins = index.instrs.get(parent)
        cmp_ = comp(parent) if ins is not None else "unattributed"
        cat = "RNG (threefry)" if ins is not None and op_category(index, ins) == "RNG (threefry)" \
            else "loop/cond/executor overhead"
        cross[(cmp_, cat)] += excl
        cross_n[(cmp_, cat)] += n
    cross[("unattributed", "profiler markers")] += markers
    ops.sort(key=lambda r: -r["exclusive_s"])
    sum_by = lambda table, pos, key: sum(v for k, v in table.items() if k[pos] == key)
    return {"total_s": sum(cross.values()) / 1e9, "events": sum(n for _, n in by_op.values()),
            "events_all": sum(cross_n.values()), "unmatched_events": sum(unmatched.values()),
            "unmatched_names": dict(unmatched.most_common(8)), "markers_s": markers / 1e9, "markers_n": markers_n,
            "by_category": {c: sum_by(cross, 1, c) / 1e9 for c in CATEGORIES},
            "events_by_category": {c: sum_by(cross_n, 1, c) for c in CATEGORIES},
            "by_component": {c: sum_by(cross, 0, c) / 1e9 for c in COMPONENTS},
            "events_by_component": {c: sum_by(cross_n, 0, c) for c in COMPONENTS},
            "component_x_category": {c: {k: cross[(c, k)] / 1e9 for k in CATEGORIES if cross[(c, k)]}
                                     for c in COMPONENTS},
            "component_x_category_events": {c: {k: cross_n[(c, k)] for k in CATEGORIES if cross_n[(c, k)]}
                                            for c in COMPONENTS},
            "ops": ops}


def corrected(tr: dict) -> dict:
    """The trace's tables less the profiler's cost: the `end:` markers dropped, `overhead_per_event_s` (calibrated
    on a probe program, `calibrate_profiler`) taken off per recorded event (floored at 0), and the rest scaled by
    one factor so that the total is the untraced chunk's CPU time (the traced run is also slower across the board:
    its buffers crowd the caches). Shares depend on the per-event cost only."""
    over = tr.get("overhead_per_event_s", 0.0)
    fix = lambda t, n: max(t - over * n, 0.0)
    cross = {c: {k: fix(v, tr["component_x_category_events"][c].get(k, 0)) for k, v in row.items()
                 if k != "profiler markers"} for c, row in tr["component_x_category"].items()}
    total = sum(sum(row.values()) for row in cross.values())
    scale = tr["untraced_cpu_s"] / total if tr.get("untraced_cpu_s") and total > 0 else 1.0
    cross = {c: {k: v * scale for k, v in row.items()} for c, row in cross.items()}
    by_cat = {k: sum(row.get(k, 0.0) for row in cross.values()) for k in CATEGORIES if k != "profiler markers"}
    by_comp = {c: sum(row.values()) for c, row in cross.items()}
    ops = [{**o, "exclusive_s": fix(o["exclusive_s"], o["count"]) * scale} for o in tr["ops"]]
    ops.sort(key=lambda r: -r["exclusive_s"])
    return {"total_s": sum(by_cat.values()), "by_category": by_cat, "by_component": by_comp,
            "component_x_category": cross, "ops": ops, "scale": scale}


def trim_ops(tr: dict) -> dict:
    """`tr` with its per-instruction rows (`ops`, one per executed HLO instruction: ~1,200 for the paper chunk) cut
    to the TOP_OPS largest raw and the TOP_OPS largest less the profiler cost (an op's corrected time does not depend
    on the other rows, so trimming again keeps the same rows); `ops_all` keeps the full count. The tables by
    category and component are computed before, from every op; `--keep-trace` keeps the whole trace."""
    ops = tr["ops"]
    keep = {o["name"] for o in ops[:TOP_OPS]} | {o["name"] for o in corrected(tr)["ops"][:TOP_OPS]}
    tr.setdefault("ops_all", len(ops))
    tr["ops"] = [o for o in ops if o["name"] in keep]
    return tr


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
                        parse_hlo(compiled.as_text()))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    events = max(agg["events_all"], 1)
    return {"steps": steps, "events": agg["events_all"], "untraced_cpu_s": untraced, "traced_cpu_s": traced,
            "markers_s": agg["markers_s"], "untraced_us_per_thunk": 1e6 * untraced / events,
            "overhead_per_event_s": max(traced - untraced - agg["markers_s"], 0.0) / events}


def events_from_xspace(path):
    """(line, name, start_ns, dur_ns) of every event on the host CPU plane (small programs run their thunks on the
    calling Python thread, larger ones on XLA's pool), per line in start order (a line found out of order is
    sorted; XLines come sorted)."""
    data = jax.profiler.ProfileData.from_file(str(path))
    plane = data.find_plane_with_name("/host:CPU")
    for i, line in enumerate(plane.lines if plane is not None else ()):
        starts = [ev.start_ns for ev in line.events]
        if all(a <= b for a, b in zip(starts, starts[1:])):
            for ev in line.events:
                yield i, ev.name, ev.start_ns, ev.duration_ns
        else:
            yield from sorted(((i, ev.name, ev.start_ns, ev.duration_ns) for ev in line.events),
                              key=lambda e: (e[2], -e[3]))


def events_from_trace_json(path) -> list:
    """The same from a Chrome/Perfetto `trace.json.gz` (complete 'X' events; microseconds turned to ns)."""
    with gzip.open(path, "rt") if str(path).endswith(".gz") else open(path) as f:
        trace = json.load(f)
    out = [(e.get("tid"), e["name"], float(e["ts"]) * 1e3, float(e.get("dur", 0.0)) * 1e3)
           for e in trace["traceEvents"] if e.get("ph") == "X" and e.get("pid") is not None]
    out.sort(key=lambda e: (str(e[0]), e[2], -e[3]))
    return out


# --- method 1: component programs ------------------------------------------------------------------------------

def _keys(key, *shape):
    """A typed key array of `shape` (one key per scanned step and, with a second axis, per update)."""
    return jax.random.split(key, int(np.prod(shape))).reshape(shape)


def env_program(cfg):
    """`run(env_state, obs, step, action, reset_keys, step_keys, c)`: cfg.chunk_steps steps of the 64 vmapped
    environments (`env.step`, incl. observe and reward), with `env.reset` at episode boundaries under the trainer's
    `lax.cond`; the per-environment keys come in split (the split is the trainer's, glue)."""
    n_steps, ep = cfg.chunk_steps, cfg.env.episode_steps
    v_reset = jax.vmap(envlib.reset, in_axes=(0, None))
    v_step = jax.vmap(envlib.step, in_axes=(0, 0, 0, None))

    def run(env_state, obs, step, action, reset_keys, step_keys, c):
        def body(carry, ks):
            env_state, obs, step, acc = carry
            obs, env_state = jax.lax.cond(step % ep == 0, lambda: v_reset(ks[0], c.env), lambda: (obs, env_state))
            next_obs, env_state, reward, *_ = v_step(ks[1], env_state, action, c.env)
            return (env_state, next_obs, step + 1, acc + jnp.sum(reward)), None

        carry = (env_state, obs, step, jnp.zeros((), obs.dtype))
        (env_state, obs, _, acc), _ = jax.lax.scan(body, carry, (reset_keys, step_keys), length=n_steps)
        return env_state, obs, acc

    return run


def explore_program(cfg):
    """`run(actor_params, obs_seq, keys, c)`: `explore` (actor forward plus noise) on each step's 64 observations."""
    def run(actor_params, obs_seq, keys, c):
        def body(acc, x):
            return acc + jnp.sum(explore(x[1], c.td3, actor_params, x[0])), None
        return jax.lax.scan(body, jnp.zeros((), obs_seq.dtype), (obs_seq, keys))[0]

    return run


def add_program(cfg):
    """`run(buffer, obs, action, reward, next_obs, terminal, valid)`: one `buffer_add` of 64 rows per step."""
    def run(buf, *seqs):
        return jax.lax.scan(lambda b, x: (buffer_add(b, *x), None), buf, seqs)[0]

    return run


def sample_program(cfg):
    """`run(buffer, keys)`: `updates_per_step` `buffer_sample`s of one minibatch per step (summed, to keep them)."""
    batch = cfg.td3.batch_size

    def run(buf, keys):
        def one(acc, k):
            return acc + sum(jnp.sum(x) for x in jax.tree.leaves(buffer_sample(buf, k, batch))), None

        def body(acc, ks):
            return jax.lax.scan(one, acc, ks)[0], None

        return jax.lax.scan(body, jnp.zeros((), buf.obs.dtype), keys)[0]

    return run


def _slice_batch(pool: Transition, offset, batch: int) -> Transition:
    """`batch` consecutive rows of the minibatch pool from `offset` (wrapping before the end)."""
    rows = pool.reward.shape[0]
    offset = offset % max(rows - batch, 1)
    return jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, offset, batch), pool)


def update_program(cfg):
    """`run(agent, pool, keys, td3_cfg)`: `updates_per_step` `td3_update`s per step, as the trainer's inner scan,
    on minibatches sliced from a pool (the sampling is timed apart)."""
    batch, n_upd = cfg.td3.batch_size, cfg.updates_per_step

    def run(agent, pool, keys, c_td3):
        def body(agent, x):
            i, ks = x

            def one(agent, y):
                j, k = y
                agent, m = td3_update(agent, _slice_batch(pool, (i * n_upd + j) * batch, batch), k, c_td3)
                return agent, m["critic_loss"]

            agent, losses = jax.lax.scan(one, agent, (jnp.arange(n_upd), ks))
            return agent, jnp.sum(losses)

        agent, losses = jax.lax.scan(body, agent, (jnp.arange(keys.shape[0]), keys))
        return agent, jnp.sum(losses)

    return run


def rng_program(cfg):
    """`run(key, buffer_size)`: the random draws of one vector step alone, as the trainer and `td3_update` make them
    (6-way split, exploration and warm-up normals, the 64 environment keys, per update a 2-way split, the minibatch
    `randint` and the target-noise normal, per actor update the CAPS normal; the resets' draws left out)."""
    n_envs, n_upd, batch = cfg.num_envs, cfg.updates_per_step, cfg.td3.batch_size
    obs_dim, actor_per_step = envlib.obs_dim(cfg.env), max(cfg.updates_per_step // cfg.td3.policy_delay, 1)

    def run(key, size):
        def one(acc, k):
            k_sample, k_update = jax.random.split(k)
            idx = jax.random.randint(k_sample, (batch,), 0, size)
            noise = jax.random.normal(k_update, (batch, ACT_DIM))
            return acc + jnp.sum(idx).astype(jnp.float32) + jnp.sum(noise), k_update

        def body(carry, _):
            key, acc = carry
            key, k_reset, k_act, k_warm, k_env, k_upd = jax.random.split(key, 6)
            acc = acc + jnp.sum(jax.random.normal(k_act, (n_envs, ACT_DIM))) \
                + jnp.sum(jax.random.normal(k_warm, (n_envs, ACT_DIM)))
            acc = acc + jnp.sum(jax.random.key_data(jax.random.split(k_env, n_envs))).astype(jnp.float32)
            acc, k_last = jax.lax.scan(one, acc, jax.random.split(k_upd, n_upd))
            for i in range(actor_per_step):
                eps = jax.random.normal(jax.random.fold_in(k_last[-1 - i], 1), (batch, obs_dim))
                acc = acc + jnp.sum(eps)
            return (key, acc), None

        return jax.lax.scan(body, (key, jnp.zeros(())), None, length=cfg.chunk_steps)[0][1]

    return run


def rng_program_fewer(cfg):
    """The same draws with fewer threefry calls per vector step: one 5-way split, ONE normal for the exploration,
    warm-up, target-noise and CAPS draws (sliced apart), one `randint` for both updates' minibatches, the 64
    environment keys. Other random streams than the trainer's (the same distributions)."""
    n_envs, n_upd, batch = cfg.num_envs, cfg.updates_per_step, cfg.td3.batch_size
    obs_dim, actor_per_step = envlib.obs_dim(cfg.env), max(cfg.updates_per_step // cfg.td3.policy_delay, 1)
    n_normal = 2 * n_envs * ACT_DIM + n_upd * batch * ACT_DIM + actor_per_step * batch * obs_dim

    def run(key, size):
        def body(carry, _):
            key, acc = carry
            key, k_normal, k_env, k_idx, _ = jax.random.split(key, 5)
            z = jax.random.normal(k_normal, (n_normal,))
            acc = acc + jnp.sum(z[:2 * n_envs * ACT_DIM]) + jnp.sum(z[2 * n_envs * ACT_DIM:])
            acc = acc + jnp.sum(jax.random.key_data(jax.random.split(k_env, n_envs))).astype(jnp.float32)
            idx = jax.random.randint(k_idx, (n_upd, batch), 0, size)
            return (key, acc + jnp.sum(idx).astype(jnp.float32)), None

        return jax.lax.scan(body, (key, jnp.zeros(())), None, length=cfg.chunk_steps)[0][1]

    return run


# --- prototype: one packed replay row per transition ---------------------------------------------------------------

@struct.dataclass
class PackedBuffer:
    """The replay buffer as one (C, 2 obs_dim + act_dim + 2) array, each row obs | action | reward | next_obs |
    terminal, so a minibatch is one gather instead of five."""

    rows: jax.Array
    ptr: jax.Array
    size: jax.Array
    obs_dim: int = struct.field(pytree_node=False, default=0)


def packed_init(capacity: int, obs_dim: int, act_dim: int, dtype=jnp.float32, n_step: bool = False) -> PackedBuffer:
    """`buffer_init` packed: one zero row per transition (1-step returns only)."""
    if n_step:
        raise ValueError("the packed prototype holds 1-step transitions only")
    counter = jnp.zeros((), jnp.int32)
    return PackedBuffer(jnp.zeros((capacity, 2 * obs_dim + act_dim + 2), dtype), counter, counter, obs_dim)


def packed_add(buf: PackedBuffer, obs, action, reward, next_obs, terminal, valid=None) -> PackedBuffer:
    """`buffer_add` packed: the rows concatenated and written by `buffer_add` itself, as the obs column of a buffer
    whose other columns are empty or unused (XLA drops their writes)."""
    rows = jnp.concatenate([obs, action, reward[:, None], next_obs, terminal[:, None]], axis=1)
    capacity, n = buf.rows.shape[0], reward.shape[0]
    none, unused = jnp.zeros((n, 0), rows.dtype), jnp.zeros(n, rows.dtype)
    view = ReplayBuffer(buf.rows, jnp.zeros((capacity, 0), rows.dtype), jnp.zeros(capacity, rows.dtype),
                        jnp.zeros((capacity, 0), rows.dtype), jnp.zeros(capacity, rows.dtype), buf.ptr, buf.size)
    view = buffer_add(view, rows, none, unused, none, unused, valid)
    return buf.replace(rows=view.obs, ptr=view.ptr, size=view.size)


def packed_sample(buf: PackedBuffer, key, batch_size: int) -> Transition:
    """`buffer_sample` packed: the same row indices (the same `randint`), one gather, the columns sliced apart."""
    idx = jax.random.randint(key, (batch_size,), 0, buf.size)
    r, o = buf.rows[idx], buf.obs_dim
    return Transition(obs=r[:, :o], action=r[:, o:o + ACT_DIM], reward=r[:, o + ACT_DIM],
                      next_obs=r[:, o + ACT_DIM + 1:2 * o + ACT_DIM + 1], terminal=r[:, 2 * o + ACT_DIM + 1])


class packed_rows:
    """Context: `auvjax.trainer` builds its programs with the packed buffer (its module's buffer functions swapped
    while the context holds; trace and compile inside it)."""

    def __enter__(self):
        self._saved = trainerlib.buffer_init, trainerlib.buffer_add, trainerlib.buffer_sample
        trainerlib.buffer_init, trainerlib.buffer_add, trainerlib.buffer_sample = packed_init, packed_add, \
            packed_sample
        return self

    def __exit__(self, *exc):
        trainerlib.buffer_init, trainerlib.buffer_add, trainerlib.buffer_sample = self._saved
        return False


# --- the actor loss before and after td3.py adopted suggestions 1 and 2 --------------------------------------------

def _caps_on(c):
    return (c.caps_temporal > 0) | (c.caps_spatial > 0)


def actor_loss_before(c, params, critic_params, batch: Transition, key):
    """The actor loss as `td3_update` computed it BEFORE suggestions 1 and 2 were adopted (kept only as the "before"
    side of the comparison): -mean Q1(s, pi(s)) from both critics' forward (Q2 dropped), plus, under a `lax.cond` on
    the CAPS weights, the old `caps_penalty`: three more actor forwards, on s, s' and s + sigma eps (the same eps
    draw as `caps_actions`: `normal(fold_in(key, 1), obs.shape)`)."""
    apply = lambda obs: policy_apply(c, params, obs)
    obs, next_obs = batch.obs, batch.next_obs
    q1, _ = DoubleCritic(c.critic_hidden, c.critic_layer_norm).apply(critic_params, obs, apply(obs))

    def penalty():
        a = apply(obs)
        eps = jax.random.normal(jax.random.fold_in(key, 1), obs.shape, obs.dtype)
        temporal = jnp.mean(jnp.sum((a - apply(next_obs)) ** 2, axis=-1))
        spatial = jnp.mean(jnp.sum((a - apply(obs + c.caps_sigma * eps)) ** 2, axis=-1))
        return (c.caps_temporal * temporal + c.caps_spatial * spatial).astype(q1.dtype)

    return -jnp.mean(q1) + jax.lax.cond(_caps_on(c), penalty, lambda: jnp.zeros((), q1.dtype))


def actor_loss_after(c, params, critic_params, batch: Transition, key, q1_only: bool = True):
    """The actor loss from td3.py's own pieces, as `td3_update` now computes it (actor_q "q1"): pi(s) and the CAPS
    penalty from ONE batched actor pass (`caps_actions`, under the same `lax.cond` on the CAPS weights as
    td3_update's), then -mean `q1_apply`; with `q1_only` False both critics run and Q2 is dropped (suggestion 1
    alone)."""
    apply = lambda obs: policy_apply(c, params, obs)
    obs = batch.obs
    a, penalty = jax.lax.cond(_caps_on(c), lambda: caps_actions(c, apply, obs, batch.next_obs,
                                                                 jax.random.fold_in(key, 1)),
                              lambda: (apply(obs), jnp.zeros((), obs.dtype)))
    if q1_only:
        q1 = q1_apply(c, critic_params, obs, a)
    else:
        q1, _ = DoubleCritic(c.critic_hidden, c.critic_layer_norm).apply(critic_params, obs, a)
    return -jnp.mean(q1) + penalty.astype(q1.dtype)


# "before": the pre-change loss; "batched": suggestion 1 (caps_actions, both critics); "batched_q1": 1 and 2, the
# loss td3_update now computes
ACTOR_LOSSES = {"before": actor_loss_before,
                "batched": lambda *a: actor_loss_after(*a, q1_only=False),
                "batched_q1": actor_loss_after}


def actor_loss_program(cfg, loss_fn):
    """`run(actor_params, critic_params, pool, keys, td3_cfg)`: one actor-loss gradient per step (the chunk's
    actor updates: one per vector step at policy_delay 2), each followed by a small SGD step on the actor."""
    batch = cfg.td3.batch_size

    def run(actor_params, critic_params, pool, keys, c_td3):
        def body(params, x):
            i, k = x
            b = _slice_batch(pool, i * batch, batch)
            loss, g = jax.value_and_grad(lambda p: loss_fn(c_td3, p, critic_params, b, k))(params)
            return jax.tree.map(lambda p, d: p - 1e-4 * d, params, g), loss

        params, losses = jax.lax.scan(body, actor_params, (jnp.arange(keys.shape[0]), keys))
        return params, jnp.sum(losses)

    return run


def max_rel_diff(a, b) -> float:
    """max |a - b| / max |a| over the leaves of two pytrees."""
    diffs = [float(jnp.max(jnp.abs(x - y)) / jnp.maximum(jnp.max(jnp.abs(x)), 1e-30))
             for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))]
    return max(diffs)


# --- timing ----------------------------------------------------------------------------------------------------

def _ready(tree):
    return jax.block_until_ready([x for x in jax.tree.leaves(tree) if isinstance(x, jax.Array)])


def copy_tree(tree):
    """A fresh device copy of every array leaf (for a program that donates its input)."""
    return jax.tree.map(lambda x: jnp.copy(x) if isinstance(x, jax.Array) else x, tree)


def same_bits(a, b) -> bool:
    """True when two pytrees have bit-identical leaves."""
    return all(bool(jnp.array_equal(x, y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@dataclass
class Program:
    """A compiled program, how to build its arguments (fresh for each run when it donates them), the vector steps
    one run covers, and what to do with each output (the chunk feeds its state back)."""

    compiled: object
    make_args: object
    steps: int
    compile_s: float | None
    keep: object = None


def compile_program(fn, make_args, steps: int, donate=(), keep=None) -> Program:
    """Lower and compile `fn` on `make_args()`, timing the compile."""
    start = time.perf_counter()
    compiled = jax.jit(fn, donate_argnums=donate).lower(*make_args()).compile()
    return Program(compiled, make_args, steps, time.perf_counter() - start, keep)


def run_once(prog: Program) -> tuple[float, float]:
    """One run on fresh arguments (built and ready before the clocks start): (wall s, process CPU s)."""
    args = prog.make_args()
    _ready(args)
    wall, cpu = time.perf_counter(), time.process_time()
    out = prog.compiled(*args)
    _ready(out)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    if prog.keep is not None:
        prog.keep(out)
    return wall, cpu


def time_rounds(progs: dict, repeats: int, log) -> dict:
    """A warm-up run of every program, then `repeats` rounds that run each once in turn (so a busy spell of the
    shared core hits them alike); per program the best process CPU time (the primary figure: the machine's other
    jobs do not count in it) and the best wall time, in s and ms per vector step."""
    for prog in progs.values():
        run_once(prog)
    walls, cpus = collections.defaultdict(list), collections.defaultdict(list)
    for r in range(repeats):
        for name, prog in progs.items():
            w, c = run_once(prog)
            walls[name].append(w)
            cpus[name].append(c)
        log(f"  round {r + 1}/{repeats} done")
    rows = {}
    for name, prog in progs.items():
        best = min(cpus[name])
        rows[name] = {"compile_s": prog.compile_s, "cpu_s": cpus[name], "wall_s": walls[name], "best_cpu_s": best,
                      "best_wall_s": min(walls[name]), "ms_per_step": 1e3 * best / prog.steps,
                      "wall_ms_per_step": 1e3 * min(walls[name]) / prog.steps}
    return rows


def paired(rows: dict, base: str, variant: str) -> dict:
    """The variant's time over the base's, round by round (they ran back to back), their median, and best/best."""
    ratios = [v / b for b, v in zip(rows[base]["cpu_s"], rows[variant]["cpu_s"])]
    return {"ratios": ratios, "median_ratio": float(np.median(ratios)),
            "best_ratio": rows[variant]["best_cpu_s"] / rows[base]["best_cpu_s"]}


# --- the run ---------------------------------------------------------------------------------------------------

def profile_one_chunk(chunk, ref, cfg, hlo_text: str, keep_trace: Path | None) -> dict:
    """Method 2: one chunk from a copy of `ref` under `jax.profiler.trace`, its XSpace aggregated against the
    chunk's HLO; returns the aggregate, the traced chunk's wall and CPU time, and its final agent."""
    tmp = tempfile.mkdtemp(prefix="auvjax-profile-")
    try:
        st = copy_tree(ref)
        _ready(st)
        with jax.profiler.trace(tmp):
            wall, cpu = time.perf_counter(), time.process_time()
            st, _ = chunk(st, cfg)
            _ready(st)
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            export = time.perf_counter()
        export_s = time.perf_counter() - export
        agent = st.agent
        del st
        xplane = sorted(glob.glob(os.path.join(tmp, "plugins", "profile", "*", "*.xplane.pb")))
        start = time.perf_counter()
        index = parse_hlo(hlo_text)
        agg = aggregate(events_from_xspace(xplane[-1]), index)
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


def measure(cfg, repeats: int, seed: int, trace: bool, keep_trace: Path | None, prototypes: bool, log) -> dict:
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
    upd_keys, step_keys, rng_key = _keys(next(keys), n_steps, n_upd), _keys(next(keys), n_steps), next(keys)
    env_keys = (_keys(next(keys), n_steps, n_envs), _keys(next(keys), n_steps, n_envs))
    a_keys = _keys(next(keys), actor_updates)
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
    if prototypes:
        loss_args = lambda c: (lambda: (ref.agent.actor_params, ref.agent.critic_params, pool, a_keys, c))
        for name, fn in ACTOR_LOSSES.items():
            add(f"actor_loss_{name}", actor_loss_program(cfg, fn), loss_args(cfg.td3))
        progs["actor_loss_before_no_caps"] = Program(progs["actor_loss_before"].compiled, loss_args(td3_nocaps),
                                                     n_steps, None)
        add("rng_calls_fewer", rng_program_fewer(cfg), lambda: (rng_key, ref.buffer.size))
        with packed_rows():  # from its own init and first chunk: the same key, so the same state in packed rows
            progs["chunk_packed_rows"], holder_p, _ = chunk_program(make_trainer(cfg), cfg, seed, "chunk_packed_rows",
                                                                    log)
    # a program and its variants run back to back in every round, so that their per-round ratios are paired
    order = ["chunk", "chunk_packed_rows", "rng_calls", "rng_calls_fewer"]
    progs = {k: progs[k] for k in order + [k for k in progs if k not in order] if k in progs}
    log(f"timing: a warm-up run each, then {repeats} rounds of every program in turn")
    rows = time_rounds(progs, repeats, log)
    for name, row in rows.items():
        log(f"  {name:<28} {row['ms_per_step']:8.3f} ms per vector step (CPU; wall {row['wall_ms_per_step']:.3f})")
    res["programs"] = rows
    if prototypes:
        # both chunks' warm-up runs went on from the same state: compare their agents bit for bit
        rows["chunk_packed_rows"]["same_bits"] = same_bits(holder_p["first_agent"], holder["first_agent"])
        b = _slice_batch(pool, 0, batch)
        grad = lambda fn: jax.jit(jax.value_and_grad(lambda p: fn(cfg.td3, p, ref.agent.critic_params, b,
                                                                 a_keys[0])))(ref.agent.actor_params)
        ref_grad = grad(actor_loss_before)
        res["actor_loss_check"] = {name: {"loss_rel_diff": abs(float(grad(fn)[0] - ref_grad[0]))
                                          / max(abs(float(ref_grad[0])), 1e-30),
                                          "grad_max_rel_diff": max_rel_diff(ref_grad[1], grad(fn)[1])}
                                   for name, fn in ACTOR_LOSSES.items() if name != "before"}
    if prototypes:
        res["paired"] = {f"{v} / {b}": paired(rows, b, v) for b, v in (
            ("chunk", "chunk_packed_rows"), ("rng_calls", "rng_calls_fewer"),
            ("actor_loss_before", "actor_loss_batched"), ("actor_loss_batched", "actor_loss_batched_q1"),
            ("actor_loss_before", "actor_loss_batched_q1"), ("actor_loss_before", "actor_loss_before_no_caps"))}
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


def opportunities(res: dict) -> list:
    """The measured (or, from the trace, estimated) ways to cut time per update, each with its expected gain: the
    base's best time x (1 - the median of the round-by-round ratios variant / base)."""
    whole, out, pr = res["whole_ms_per_step"], [], res["programs"]
    if "paired" not in res:
        return out
    pair = lambda variant, base: res["paired"][f"{variant} / {base}"]
    ratios = lambda p: ", ".join(f"{r:.3f}" for r in p["ratios"])

    def row(name, change, base, variant, measured, check):
        p = pair(variant, base)
        gain = pr[base]["ms_per_step"] * (1.0 - p["median_ratio"])
        per_round = f" (ratio per round {ratios(p)}; median {p['median_ratio']:.3f})"
        measured = measured.replace("{ratio}", per_round) if "{ratio}" in measured else measured + per_round
        out.append({"name": name, "change": change, "measured": measured, "gain_ms_per_step": gain,
                    "gain_share": gain / whole, "check": check})

    rel = lambda x: "exactly" if x == 0 else f"to {x:.0e}"

    chk = res["actor_loss_check"]
    ms = lambda name: pr[name]["ms_per_step"]
    both = pair("actor_loss_batched_q1", "actor_loss_before")
    row("one batched actor forward for the CAPS terms",
        "in td3.py's actor loss, evaluate the actor once on concatenate([obs, next_obs, obs + sigma eps]) (3 x batch "
        "rows) and split the actions for -Q1(s, a), the temporal and the spatial term, instead of the Q term's forward "
        "plus the pre-change `caps_penalty`'s three (`actor_loss_before`); keep the `lax.cond` on the CAPS weights, "
        "choosing between this and the plain forward. Adopted: td3.py's `caps_actions`",
        "actor_loss_before", "actor_loss_batched",
        f"the actor-loss gradient alone, one per vector step: {ms('actor_loss_before'):.3f} -> "
        f"{ms('actor_loss_batched'):.3f} ms per vector step",
        f"same loss {rel(chk['batched']['loss_rel_diff'])}, same gradient "
        f"{rel(chk['batched']['grad_max_rel_diff'])} (relative; the same eps draw)")
    row("Q1 only in the actor loss",
        "the actor loss used Q1 alone, but `DoubleCritic.apply` ran both twins forward and backward; apply "
        "`QNetwork` to the ensemble's index 0 instead. Adopted: td3.py's `q1_apply` (actor_q q1)",
        "actor_loss_batched", "actor_loss_batched_q1",
        f"on top of row 1: {ms('actor_loss_batched'):.3f} -> {ms('actor_loss_batched_q1'):.3f} ms per vector step; "
        f"rows 1 and 2 together {ms('actor_loss_before'):.3f} -> {ms('actor_loss_batched_q1'):.3f} (median ratio "
        f"{both['median_ratio']:.3f}: {ms('actor_loss_before') * (1 - both['median_ratio']):.3f} ms per vector "
        f"step, {_pct(ms('actor_loss_before') * (1 - both['median_ratio']) / whole)} of the chunk)",
        f"same gradient as the pre-change loss {rel(chk['batched_q1']['grad_max_rel_diff'])} (relative)")
    row("fewer random draws",
        "the trainer's threefry is unrolled already (auvjax/threefry.py); what is left is the number of draws: one "
        "5-way split, one `normal` for exploration, warm-up, both updates' target noise and the CAPS eps, sliced "
        "apart, one `randint` for both minibatches (td3_update would take its noise as an argument; other random "
        "streams, the same distributions), local `rng_program_fewer`",
        "rng_calls", "rng_calls_fewer",
        f"the draws alone {ms('rng_calls'):.3f} -> {ms('rng_calls_fewer'):.3f} ms per vector step",
        "other random streams: not measured in the chunk")
    packed = pr["chunk_packed_rows"]
    row("one gather per minibatch (packed buffer rows)",
        "`buffer_sample` gathers 5 arrays (obs, action, reward, next_obs, terminal) of the same random rows; one "
        "packed row of 2 obs_dim + act_dim + 2 floats per transition makes it one gather, sliced apart (local "
        "`packed_rows`: the trainer built with `PackedBuffer`)",
        "chunk", "chunk_packed_rows",
        f"whole chunk {whole:.3f} -> {packed['ms_per_step']:.3f} ms per vector step, compile "
        f"{pr['chunk']['compile_s']:.1f} -> {packed['compile_s']:.1f} s",
        f"same bits as the chunk: {packed['same_bits']}")
    return out


def _num(x) -> str:
    return "n/a" if x is None else f"{x:.2f}"


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def markdown(rep: dict) -> str:
    """The report as Markdown."""
    res, env, cfgd = rep["results"], rep["environment"], rep["config"]
    pr, whole = res["programs"], res["whole_ms_per_step"]
    lines = [
        "# Where the time of one training chunk goes", "",
        f"`{rep['command']}` ({rep['wall_s']:.0f} s wall). {rep['preset_note']} "
        + ("Suggestions 1 and 2 below (one batched actor pass for the CAPS terms, Q1 alone in the actor loss) were "
           "adopted in td3.py after this run (`caps_actions`, `q1_apply`), so a rerun measures the new code: the "
           "numbers here are the code before." if "td3_actor_loss" not in rep else
           f"td3.py's actor loss: {rep['td3_actor_loss']}; this run's chunk and TD3 rows measure it, and suggestions "
           "1 and 2 below compare it with the pre-change loss (`actor_loss_before`)."), "",
        f"Machine: {env['cpu_model']} ({env['cpu_count']} CPUs); the process ran on core(s) {rep['affinity']} "
        f"(`taskset`); JAX {env['jax']} on {env['backend']}; load average {_num(env['load_avg_1min_start'])} at the "
        f"start, {_num(env['load_avg_1min_end'])} at the end (the machine is shared). Every time is the best of {rep['repeats']} "
        "runs, after a warm-up run, of the process's CPU time (what other jobs on the core do not count in); the "
        "best wall times are beside them. Ratios matter, absolute times do not.", "",
        f"Config: {cfgd['num_envs']} environments, {cfgd['updates_per_step']} TD3 updates per vector step, actor "
        f"{cfgd['actor_hidden']} / critic {cfgd['critic_hidden']}, batch {cfgd['batch_size']}, policy delay "
        f"{cfgd['policy_delay']}, CAPS temporal {cfgd['caps_temporal']} / spatial {cfgd['caps_spatial']}, "
        + ("" if "actor_q" not in cfgd else f"actor_q {cfgd['actor_q']}, target_update {cfgd['target_update']}, "
           f"critic LayerNorm {cfgd['critic_layer_norm']}, ")
        + f"obs_dim "
        f"{cfgd['obs_dim']}, buffer {cfgd['buffer_size']:,}, {cfgd['dtype']}. A chunk is {cfgd['chunk_steps']} "
        f"vector steps ({cfgd['chunk_steps'] * cfgd['num_envs']:,} env steps, "
        f"{cfgd['chunk_steps'] * cfgd['updates_per_step']:,} critic and {res['actor_updates_per_chunk']:,} actor "
        "updates), timed past the warm-up (from the state after the first chunk).", "",
        f"## 1. Component timing: each part alone, a jitted scan of {cfgd['chunk_steps']} vector steps", "",
        "| part | ms per vector step (CPU) | share of the chunk | wall ms per vector step | compile s |",
        "|---|---|---|---|---|"]
    prog_of = {"env (step + reset)": "env", "exploration": "exploration", "buffer_add": "buffer_add",
               "buffer_sample": "buffer_sample", "critic_update": "critic_only"}
    wall_of = {"actor_targets (excl. CAPS)": pr["update_no_caps"]["wall_ms_per_step"]
               - pr["critic_only"]["wall_ms_per_step"],
               "caps": pr["update_full"]["wall_ms_per_step"] - pr["update_no_caps"]["wall_ms_per_step"]}
    for part, ms in res["components_ms_per_step"].items():
        if part.startswith("glue"):
            continue
        p = pr.get(prog_of.get(part, ""), {})
        wall = p.get("wall_ms_per_step", wall_of.get(part))
        comp = "" if p.get("compile_s") is None else f"{p['compile_s']:.1f}"
        lines.append(f"| {part} | {ms:.3f} | {_pct(ms / whole)} | {wall:.3f} | {comp} |")
    glue = res["components_ms_per_step"]["glue (chunk - parts)"]
    lines += [f"| **sum of the parts** | {res['parts_sum_ms_per_step']:.3f} | "
              f"{_pct(res['parts_sum_ms_per_step'] / whole)} | | |",
              f"| glue (whole - parts: trainer.py's key splits, selects, finite checks, statistics, loop) | "
              f"{glue:.3f} | {_pct(glue / whole)} | | |",
              f"| **whole chunk** | {whole:.3f} | 100% | {pr['chunk']['wall_ms_per_step']:.3f} | "
              f"{pr['chunk']['compile_s']:.1f} |"]
    r = pr["rng_calls"]
    lines += [f"| *cross-cut, inside the parts above: the step's random draws alone* | {r['ms_per_step']:.3f} | "
              f"{_pct(r['ms_per_step'] / whole)} | {r['wall_ms_per_step']:.3f} | {r['compile_s']:.1f} |", "",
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
              f"CAPS {res['per_update_ms']['caps']:.3f} ms.", ""]
    tr = res.get("trace")
    if tr is not None:
        cc, fixed, cal = rep["cross_check"], corrected(tr), tr["calibration"]
        total, steps = fixed["total_s"], cfgd["chunk_steps"]
        lines += [
            "## 2. The XLA profile of one chunk", "",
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
            f"{tr['export_s']:.0f} s, parsing {tr['parse_s']:.0f} s.", "",
            "| op category | s (raw, traced) | s (less profiler cost) | share | share, raw | events per vector step |",
            "|---|---|---|---|---|---|"]
        raw_total = tr["total_s"] - tr["markers_s"]
        for cat in CATEGORIES:
            if cat == "profiler markers":
                continue
            lines.append(f"| {cat} | {tr['by_category'][cat]:.3f} | {fixed['by_category'][cat]:.3f} | "
                         f"{_pct(fixed['by_category'][cat] / total)} | {_pct(tr['by_category'][cat] / raw_total)} | "
                         f"{tr['events_by_category'][cat] / steps:.0f} |")
        lines += ["", "By component: the innermost auvjax function in the op's stack frames (the HLO's StackFrames "
                  "table); `no_source_info`: ops XLA made without metadata (loop-carry copies, a few small dots and "
                  "reductions of the update loop); `unattributed`: the top-level executor. Since td3.py's "
                  "`caps_actions` (suggestion 1), the Q term's actor forward is part of the one batched CAPS pass, so "
                  "there `caps` holds it too, while method 1's CAPS is only that pass's cost beyond the plain forward.",
                  "",
                  "| component | s (less profiler cost) | share | its largest categories |", "|---|---|---|---|"]
        for c in COMPONENTS:
            t = fixed["by_component"][c]
            cats = sorted(((v, k) for k, v in fixed["component_x_category"][c].items()), reverse=True)[:3]
            lines.append(f"| {c} | {t:.3f} | {_pct(t / total)} | "
                         + ", ".join(f"{k} {_pct(v / total)}" for v, k in cats if v > 0) + " |")
        lines += ["", "### The two methods side by side", "",
                  "| part | method 1 ms per step | method 1 share | trace share | trace share, raw | gap (points) |",
                  "|---|---|---|---|---|---|"]
        for part, r in cc["rows"].items():
            lines.append(f"| {part} | {r['method1_ms']:.3f} | {_pct(r['method1_share'])} | "
                         f"{_pct(r['trace_share'])} | {_pct(r['trace_share_raw'])} | {r['gap_points']:+.1f} |")
        lines += ["", f"Largest gap: {cc['max_abs_gap_points']:.1f} percentage points; the trace's corrected total "
                  f"{cc['corrected_total_s']:.2f} s against the untraced chunk's {cc['untraced_cpu_s']:.2f} s CPU.",
                  "", "### Top ops (less the profiler cost)", "",
                  "| op | category | component | calls | us per call | share | shape | source |",
                  "|---|---|---|---|---|---|---|---|"]
        for o in fixed["ops"][:25]:
            lines.append(f"| `{o['name']}` | {o['category']} | {o['component']} | {o['count']} | "
                         f"{1e6 * o['exclusive_s'] / o['count']:.1f} | {_pct(o['exclusive_s'] / total)} | "
                         f"`{o['shape']}` | {o['source']} |")
        lines.append("")
    lines += ["## What it says", ""] + [f"- {t}" for t in rep["findings"]] + [""]
    lines += ["## Opportunities to cut time per update", "",
              "| # | change | measured | expected gain per vector step | of the chunk | check |",
              "|---|---|---|---|---|---|"]
    for i, o in enumerate(rep["opportunities"], 1):
        lines.append(f"| {i} | **{o['name']}**: {o['change']} | {o['measured']} | {o['gain_ms_per_step']:.3f} ms | "
                     f"{_pct(o['gain_share'])} | {o['check']} |")
    lines += ["", "Each gain is the base's best time x (1 - the median over the rounds of variant / base, run back to "
              "back); a negative gain is a loss. The rows touch different ops, so their gains add roughly (row 2 is "
              "measured on top of row 1). Nothing under auvjax/ is changed by the script: the pre-change actor loss "
              "and the variants of rows 3 and 4 are local functions of experiments/profile_chunk.py.", ""]
    return "\n".join(lines)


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
    p.add_argument("--no-prototypes", action="store_true", help="skip the prototypes of cheaper variants")
    p.add_argument("--rebuild", action="store_true",
                   help="measure nothing: rebuild profile_chunk.md and the JSON's derived parts (cross-check, findings, "
                        "opportunities) from the profile_chunk.json already in --out")
    p.add_argument("--keep-trace", default=None, metavar="DIR",
                   help="also keep the profiler's output (xplane.pb, trace.json.gz) and the chunk's HLO in DIR")
    return p.parse_args(argv)


def main(argv=None) -> int:
    """Run both methods and the prototypes, write profile_chunk.md and .json."""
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
    res = measure(cfg, args.repeats, args.seed, not args.no_trace, keep, not args.no_prototypes, log)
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
    """Add the derived parts (cross-check, opportunities, findings) to `rep` and write the .json and .md."""
    res = rep["results"]
    if "trace" in res:
        trim_ops(res["trace"])
        rep["cross_check"] = cross_check(res)
    rep["opportunities"] = opportunities(res)
    rep["findings"] = findings(rep)
    with cli.writing(PROG, "--out", out):
        report.write(out / "profile_chunk.json", rep, markdown)
    log("\n".join(rep["findings"]))
    log(f"wrote {out / 'profile_chunk.md'} and {out / 'profile_chunk.json'} (measured in {rep['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
