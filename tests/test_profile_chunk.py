"""experiments/profile_chunk.py: the trace parser (experiments/xla_profile.py) groups a known synthetic trace
correctly and the chunk's components attribute td3.py's functions; the component programs
(experiments/chunk_programs.py) have the trainer's shapes."""
import gzip
import importlib.util
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

from auvjax import env as envlib
from auvjax.buffer import Transition
from auvjax.trainer import ACT_DIM, make_trainer

PATH = Path(__file__).resolve().parents[1] / "experiments" / "profile_chunk.py"
sys.path.insert(0, str(PATH.parent))

import chunk_programs as cp  # noqa: E402
import xla_profile as xp  # noqa: E402


@pytest.fixture(scope="module")
def pc():
    """experiments/profile_chunk.py as a module."""
    spec = importlib.util.spec_from_file_location("profile_chunk", PATH)
    module = importlib.util.module_from_spec(spec)
    sys.modules["profile_chunk"] = module
    spec.loader.exec_module(module)
    return module


# A module in the printed format of `compiled.as_text()`: frame 1 vector_step, 2 td3_update (called from 1),
# 3 caps_penalty (from 2), 4 buffer_add (from 1); a parent is printed as its id + 1 (1: a root).
HLO = """HloModule jit_chunk, is_scheduled=true

FileNames
1 "/w/auvjax/trainer.py"
2 "/w/auvjax/td3.py"
3 "/w/auvjax/buffer.py"

FunctionNames
1 "make_trainer.<locals>.vector_step"
2 "td3_update"
3 "caps_penalty"
4 "buffer_add"

FileLocations
1 {file_name_id=1 function_name_id=1 line=10 end_line=10 column=1 end_column=9}
2 {file_name_id=2 function_name_id=2 line=20 end_line=20 column=1 end_column=9}
3 {file_name_id=2 function_name_id=3 line=30 end_line=30 column=1 end_column=9}
4 {file_name_id=3 function_name_id=4 line=40 end_line=40 column=1 end_column=9}

StackFrames
1 {file_location_id=1 parent_frame_id=1}
2 {file_location_id=2 parent_frame_id=2}
3 {file_location_id=3 parent_frame_id=3}
4 {file_location_id=4 parent_frame_id=2}

%fused_computation.1 (param_0.1: f32[256,64], param_1.1: f32[64,64]) -> f32[256,64] {
  %param_0.1 = f32[256,64]{1,0} parameter(0)
  %param_1.1 = f32[64,64]{1,0} parameter(1)
  ROOT %dot.1 = f32[256,64]{1,0} dot(%param_0.1, %param_1.1), lhs_contracting_dims={1}, rhs_contracting_dims={0}
}

%fused_computation.2 (param_0.2: f32[200,23], param_1.2: s32[64,1], param_2.2: f32[64,23]) -> f32[200,23] {
  %param_0.2 = f32[200,23]{1,0} parameter(0)
  %param_1.2 = s32[64,1]{1,0} parameter(1)
  %param_2.2 = f32[64,23]{1,0} parameter(2)
  ROOT %scatter.1 = f32[200,23]{1,0} scatter(%param_0.2, %param_1.2, %param_2.2), update_window_dims={1}
}

%fused_computation.3 (param_0.3: f32[64]) -> f32[64] {
  %param_0.3 = f32[64]{0} parameter(0)
  ROOT %add.1 = f32[64]{0} add(%param_0.3, %param_0.3)
}

%cond.1 (arg.1: (s32[], u32[4])) -> pred[] {
  %arg.1 = (s32[], u32[4]{0}) parameter(0)
  ROOT %constant.1 = pred[] constant(false)
}

%body.1 (arg.2: (s32[], u32[4])) -> (s32[], u32[4]) {
  %arg.2 = (s32[], u32[4]{0}) parameter(0)
  %get-tuple-element.1 = u32[4]{0} get-tuple-element(%arg.2), index=1
  %copy.9 = u32[4]{0} copy(%get-tuple-element.1)
  %get-tuple-element.2 = s32[] get-tuple-element(%arg.2), index=0
  ROOT %tuple.1 = (s32[], u32[4]{0}) tuple(%get-tuple-element.2, %copy.9)
}

ENTRY %main.1 (p.1: f32[256,64], p.2: f32[64,64], p.3: f32[200,23], p.4: s32[64,1], p.5: f32[64,23], p.6: (s32[], u32[4]), p.7: f32[64]) -> f32[64] {
  %p.1 = f32[256,64]{1,0} parameter(0)
  %p.2 = f32[64,64]{1,0} parameter(1)
  %p.3 = f32[200,23]{1,0} parameter(2)
  %p.4 = s32[64,1]{1,0} parameter(3)
  %p.5 = f32[64,23]{1,0} parameter(4)
  %p.6 = (s32[], u32[4]{0}) parameter(5)
  %p.7 = f32[64]{0} parameter(6)
  %ynn_fusion.1 = f32[256,64]{1,0} fusion(%p.1, %p.2), kind=kCustom, calls=%fused_computation.1, metadata={op_name="jit(chunk)/while/body/jvp(Actor)/hidden_0/dot_general" stack_frame_id=3}, backend_config={"fusion_config":{"kind":"__ynn_fusion"}}
  %scatter_fusion = f32[200,23]{1,0} fusion(%p.3, %p.4, %p.5), kind=kLoop, calls=%fused_computation.2, metadata={op_name="jit(chunk)/while/body/scatter" stack_frame_id=4}
  %while.3 = (s32[], u32[4]{0}) while(%p.6), condition=%cond.1, body=%body.1, metadata={op_name="jit(chunk)/while/body/jit(_normal)/jit(_uniform)/threefry2x32/while" stack_frame_id=3}
  ROOT %add_fusion = f32[64]{0} fusion(%p.7), kind=kLoop, calls=%fused_computation.3, metadata={op_name="jit(chunk)/while/body/add" stack_frame_id=1}
}
"""

# (line, name, start_ns, dur_ns): the threefry loop (100 ns) holds its body's executor (90 ns) holding a copy
# (20 ns) and the copy's profiler marker (1 ns); then a dot, a scatter, an add and an event not in the HLO (a Python
# span, say, dropped).
EVENTS = [(0, "while.3", 0, 100), (0, "ThunkExecutor::Execute", 5, 90), (0, "copy.9", 10, 20),
          (0, "end: copy.9", 31, 1), (0, "ynn_fusion.1", 200, 50), (0, "scatter_fusion", 300, 30),
          (0, "add_fusion", 400, 10), (0, "mystery", 500, 5)]


def _check(agg):
    cat = agg["by_category"]
    assert cat["RNG (threefry)"] == pytest.approx(99e-9)  # loop 10 + its executor 69 + the carry copy 20
    assert cat["dot (matmul)"] == pytest.approx(50e-9)
    assert cat["scatter/DUS (buffer writes)"] == pytest.approx(30e-9)
    assert cat["elementwise fusion"] == pytest.approx(10e-9)
    assert cat["profiler markers"] == pytest.approx(1e-9)
    assert cat["other"] == 0.0  # the event not in the HLO is dropped, only counted
    assert agg["total_s"] == pytest.approx(190e-9)  # the sum of the outermost events' durations
    comp = agg["by_component"]
    assert comp["caps"] == pytest.approx(149e-9)  # the dot and the whole RNG loop sit under caps_penalty
    assert comp["buffer_add"] == pytest.approx(30e-9)
    assert comp["trainer_glue"] == pytest.approx(10e-9)
    assert comp["unattributed"] == pytest.approx(1e-9)  # the marker
    assert comp["critic_update"] == 0.0
    assert agg["unmatched_events"] == 1 and agg["unmatched_names"] == {"mystery": 1}
    assert {o["name"]: o["component"] for o in agg["ops"]}["copy.9"] == "caps"


def test_parser_groups_a_synthetic_trace(pc):
    """The HLO index resolves stack frames, and `aggregate` sorts a known trace into categories and components."""
    index = xp.parse_hlo(HLO)
    assert index.instrs["while.3"].opcode == "while" and index.instrs["p.6"].shape == "(s32[], u32[4]{0})"
    chain = xp.frame_chain(index, 3)
    assert [fn for _, fn, _ in chain] == ["caps_penalty", "td3_update", "make_trainer.<locals>.vector_step"]
    assert [fn for _, fn, _ in xp.frame_chain(index, 4)] == ["buffer_add", "make_trainer.<locals>.vector_step"]
    _check(xp.aggregate(EVENTS, index, pc.component_of, pc.COMPONENTS))


UNROLLED_HLO = """HloModule jit_chunk, is_scheduled=true

%fused_computation.1 (param_0.1: u32[8]) -> u32[2,8] {
  %param_0.1 = u32[8]{0} parameter(0)
  %xor.1 = u32[8]{0} xor(%param_0.1, %param_0.1), metadata={op_name="jit(chunk)/while/body/threefry2x32_unrolled/xor"}
  ROOT %stack.1 = u32[2,8]{1,0} concatenate(%xor.1, %param_0.1), dimensions={0}, metadata={op_name="jit(chunk)/while/body/stack"}
}

%fused_computation.2 (param_0.2: u32[8]) -> u32[2,8] {
  %param_0.2 = u32[8]{0} parameter(0)
  %xor.2 = u32[8]{0} xor(%param_0.2, %param_0.2), metadata={op_name="jit(chunk)/while/body/xor"}
  ROOT %stack.2 = u32[2,8]{1,0} concatenate(%xor.2, %param_0.2), dimensions={0}, metadata={op_name="jit(chunk)/while/body/stack"}
}

ENTRY %main.1 (p.1: u32[8]) -> (u32[2,8], u32[2,8]) {
  %p.1 = u32[8]{0} parameter(0)
  %hash_fusion = u32[2,8]{1,0} fusion(%p.1), kind=kLoop, calls=%fused_computation.1, metadata={op_name="jit(chunk)/while/body/stack"}
  %other_fusion = u32[2,8]{1,0} fusion(%p.1), kind=kLoop, calls=%fused_computation.2, metadata={op_name="jit(chunk)/while/body/stack"}
  ROOT %tuple.1 = (u32[2,8]{1,0}, u32[2,8]{1,0}) tuple(%hash_fusion, %other_fusion)
}
"""


def test_unrolled_hash_fused_into_its_consumer_is_rng():
    """A fusion named after its root (a stack of key words) is RNG when it holds ops of auvjax/threefry.py's named
    hash, and only then (catches a profile that files the trainer's unrolled hash under elementwise work, as the
    fusion's own name suggests)."""
    index = xp.parse_hlo(UNROLLED_HLO)
    assert xp.op_category(index, index.instrs["hash_fusion"]) == "RNG (threefry)"
    assert xp.op_category(index, index.instrs["other_fusion"]) == "elementwise fusion"


def test_components_recognise_td3_functions(pc):
    """Ops under td3.py's `caps_actions` (or the `caps_penalty` wrapper) count as CAPS, under `q1_apply` as the actor
    branch, whatever the frames around them."""
    outer = [("td3.py", "td3_update.<locals>.actor_and_targets.<locals>.actor_loss_fn", 2),
             ("td3.py", "td3_update", 1), ("trainer.py", "make_trainer.<locals>.vector_step", 3)]
    for fn, part in (("caps_actions", "caps"), ("caps_penalty", "caps"), ("q1_apply", "actor_targets")):
        assert pc.component_of([("networks.py", "Actor.__call__", 9), ("td3.py", fn, 5)] + outer) == part, fn
        assert pc.component_of([("td3.py", fn, 5)]) == part, fn
    assert pc.component_of([("networks.py", "QNetwork.__call__", 9)] + outer[1:]) == "critic_update"


def test_trace_json_reader(pc, tmp_path):
    """A Chrome-format trace.json.gz of the same events (out of order, in us) gives the same tables."""
    trace = {"traceEvents": [{"ph": "M", "pid": 1, "name": "process_name"}]
             + [{"ph": "X", "pid": 1, "tid": 7, "ts": start / 1e3, "dur": dur / 1e3, "name": name}
                for _, name, start, dur in reversed(EVENTS)]}
    path = tmp_path / "t.trace.json.gz"
    with gzip.open(path, "wt") as f:
        json.dump(trace, f)
    events = xp.events_from_trace_json(path)
    assert [e[1] for e in events] == [e[1] for e in EVENTS]
    _check(xp.aggregate(events, xp.parse_hlo(HLO), pc.component_of, pc.COMPONENTS))


def _shapes(tree):
    """(shape, dtype) per leaf."""
    return jax.tree.map(lambda x: (x.shape, x.dtype), tree)


def test_component_programs_have_the_trainers_shapes(pc, tiny_cfg):
    """The env, buffer-add and update programs return the trainer's state pieces with its shapes and dtypes."""
    cfg = tiny_cfg
    trainer = make_trainer(cfg)
    state = jax.eval_shape(trainer.init, jax.random.key(0), cfg)
    after = state  # a chunk's scan carries the state with these shapes and dtypes
    n, e, u, b = cfg.chunk_steps, cfg.num_envs, cfg.updates_per_step, cfg.td3.batch_size
    key = lambda *shape: jax.eval_shape(lambda k: cp.split_keys(k, *shape), jax.random.key(0))
    f32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)
    env_state, obs, _ = jax.eval_shape(cp.env_program(cfg), state.env, state.obs, state.step, f32(e, ACT_DIM),
                                       key(n, e), key(n, e), cfg)
    assert _shapes(env_state) == _shapes(after.env) and _shapes(obs) == _shapes(after.obs)
    d = envlib.obs_dim(cfg.env)
    buf = jax.eval_shape(cp.add_program(cfg), state.buffer, f32(n, e, d), f32(n, e, ACT_DIM), f32(n, e), f32(n, e, d),
                         f32(n, e), jax.ShapeDtypeStruct((n, e), bool))
    assert _shapes(buf) == _shapes(after.buffer)
    pool = Transition(f32(64, d), f32(64, ACT_DIM), f32(64), f32(64, d), f32(64))
    agent, _ = jax.eval_shape(cp.update_program(cfg), state.agent, pool, key(n, u), cfg.td3)
    assert _shapes(agent) == _shapes(after.agent)
    assert jax.eval_shape(cp.sample_program(cfg), state.buffer, key(n, u)).shape == ()
    assert b <= 64


def test_the_committed_report_is_the_markdown_of_the_committed_json(pc):
    """experiments/results/profile_chunk.md is `markdown` of the profile_chunk.json beside it, line for line (the
    shared header with the JSON's provenance, every table). Catches two columns of the component table swapped, a
    section or the provenance line lost."""
    path = PATH.parents[1] / "experiments" / "results" / "profile_chunk.json"
    text = pc.markdown(json.loads(path.read_text()))
    assert text == path.with_suffix(".md").read_text() and "\nCommit `" in text
