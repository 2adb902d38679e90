"""Reading an XLA:CPU profile against its program: the optimised HLO's text indexed (instructions, computations,
stack frames), the profiler's events (an XSpace or a Chrome trace) turned into exclusive times per thunk, and those
grouped by op category and by a caller-given component of the source. Used by experiments/profile_chunk.py.
"""
from __future__ import annotations

import collections
import gzip
import json
import re
from dataclasses import dataclass

import jax

CATEGORIES = ("dot (matmul)", "elementwise fusion", "reduction", "RNG (threefry)", "scatter/DUS (buffer writes)",
              "gather/dynamic-slice (reads)", "sort", "copy/transpose/concat", "loop/cond/executor overhead",
              "profiler markers", "other")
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


def aggregate(events, index: HloIndex, component_of, components: tuple) -> dict:
    """Exclusive time and event count per op category, per component (`component_of(frame chain)`, one of
    `components`, with "no_source_info" and "unattributed" among them), per (component, category) and per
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
            "by_component": {c: sum_by(cross, 0, c) / 1e9 for c in components},
            "events_by_component": {c: sum_by(cross_n, 0, c) for c in components},
            "component_x_category": {c: {k: cross[(c, k)] / 1e9 for k in CATEGORIES if cross[(c, k)]}
                                     for c in components},
            "component_x_category_events": {c: {k: cross_n[(c, k)] for k in CATEGORIES if cross_n[(c, k)]}
                                            for c in components},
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


def trim_ops(tr: dict, top: int) -> dict:
    """`tr` with its per-instruction rows (`ops`, one per executed HLO instruction: ~1,200 for the paper chunk) cut
    to the `top` largest raw and the `top` largest less the profiler cost (an op's corrected time does not depend
    on the other rows, so trimming again keeps the same rows); `ops_all` keeps the full count. The tables by
    category and component are computed before, from every op; `--keep-trace` keeps the whole trace."""
    ops = tr["ops"]
    keep = {o["name"] for o in ops[:top]} | {o["name"] for o in corrected(tr)["ops"][:top]}
    tr.setdefault("ops_all", len(ops))
    tr["ops"] = [o for o in ops if o["name"] in keep]
    return tr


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
