"""The population program: member configs stacked leaf by leaf, and init / chunk / evaluate jitted, vmapped over
the members and sharded over a 1-D device mesh (`auvjax.sharding`), one compilation per static configuration."""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import sharding, threefry
from auvjax.evaluation import comparison, eval_sim, learned_rollout
from auvjax.rollout import make_rollout
from auvjax.streams import stream_key
from auvjax.sweep.members import Member
from auvjax.sweep.spec import SELECT_STREAM
from auvjax.trainer import TrainConfig, make_trainer, state_shapes


def stack_configs(cfgs: list[TrainConfig]) -> TrainConfig:
    """One config whose traced leaves carry a leading population axis (static fields must agree)."""
    return jax.tree.map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *cfgs)


def _python_scalar(x):
    x = np.asarray(x)
    if x.dtype == bool:
        return bool(x)
    if np.issubdtype(x.dtype, np.integer):
        return int(x)
    return float(x)


def unstack_config(stacked: TrainConfig, i: int) -> TrainConfig:
    """Member i of a stacked config with Python scalars again (tuples stay tuples: they are pytree nodes).

    Values come back at the stacked precision (float32 unless x64 is on); the sweep itself keeps each member's
    original config for its outputs.
    """
    return jax.tree.map(lambda x: _python_scalar(x[i]), stacked)


def _stream_key_data(seeds, stream: str) -> np.ndarray:
    return np.stack([np.asarray(jax.random.key_data(stream_key(int(s), stream))) for s in seeds])


class Program:
    """The jitted, vmapped, sharded init / chunk / evaluate of one static configuration.

    Traced values come from the stacked member configs given to each call; `cfg` only fixes the program. The
    state's step counters are kept unbatched (all members advance together), so the trainer's `lax.cond`s on
    them stay real branches under vmap instead of selects that would run both sides.
    """

    def __init__(self, cfg: TrainConfig, mesh=None):
        self.cfg = cfg
        self.mesh = sharding.population_mesh() if mesh is None else mesh
        trainer = make_trainer(cfg)
        self.state_shape = state_shapes(cfg)
        batched = jax.tree.map(lambda _: True, self.state_shape)
        self.batched = batched.replace(step=False, agent=batched.agent.replace(step=False))
        axes = jax.tree.map(lambda b: 0 if b else None, self.batched)
        self.state_specs = jax.tree.map(sharding.spec, self.batched)
        pop = sharding.spec(True)
        smap = lambda f, i, o: jax.shard_map(f, mesh=self.mesh, in_specs=i, out_specs=o, check_vma=False)

        def init(key_data, cfgs):
            state = jax.vmap(trainer.init)(jax.random.wrap_key_data(key_data), cfgs)
            return state.replace(step=state.step[0], agent=state.agent.replace(step=state.agent.step[0]))

        chunk = jax.vmap(trainer.chunk, in_axes=(axes, 0), out_axes=(axes, 0))
        horizon, n = cfg.eval_horizon, cfg.eval_rollouts

        def evaluate_one(c: TrainConfig, actor_params, key):
            sim = eval_sim(c.env, horizon)
            base, base_div, _ = make_rollout(sim, n)(key)
            learned, learned_div, _ = learned_rollout(c.env, c.td3, sim, n, actor_params)(key)
            return base, base_div, learned, learned_div

        def evaluate(cfgs, actor_params, key_data):
            return jax.vmap(evaluate_one)(cfgs, actor_params, jax.random.wrap_key_data(key_data))

        self._init = jax.jit(smap(init, (pop, pop), self.state_specs))
        self._chunk = jax.jit(smap(chunk, (self.state_specs, pop), (self.state_specs, pop)), donate_argnums=0)
        self._evaluate = jax.jit(smap(evaluate, (pop, pop, pop), pop))

    def configs(self, cfgs: list[TrainConfig]):
        """Stacked member configs as global arrays split over the mesh (len(cfgs) must be a multiple of it)."""
        return sharding.put(jax.device_get(stack_configs(cfgs)), self.mesh)

    def init(self, seeds, cfgs_stacked):
        """The population's initial state from per-member seeds."""
        return self._init(sharding.put(_stream_key_data(seeds, "train"), self.mesh), cfgs_stacked)

    def chunk(self, state, cfgs_stacked):
        """One chunk for every member (the state is donated); returns (state, per-member metrics)."""
        return self._chunk(state, cfgs_stacked)

    def evaluate(self, state, seeds, cfgs_stacked):
        """Validation-stream rollouts of L and LRL per member: (base, base_diverged, learned, learned_diverged),
        batched."""
        return self._evaluate(cfgs_stacked, state.agent.actor_params,
                              sharding.put(_stream_key_data(seeds, SELECT_STREAM), self.mesh))

    def host_state(self, state):
        """The state without its replay buffer, keys as key data, gathered to numpy."""
        state = state.replace(buffer=None)
        return sharding.to_host(threefry.keys_as_data(state))

    def member_state(self, host_state, i: int):
        """Member i of `host_state` as a single-member TrainState (buffer None) for checkpoint.save."""
        template = self.state_shape.replace(buffer=None)
        mask = self.batched.replace(buffer=None)
        pick = jax.tree.map(lambda x, b: x[i] if b else x, host_state, mask)
        return threefry.data_as_keys(pick, template)


def train_population(program: Program, members: list[Member], size: int | None = None,
                     on_chunk: Callable[[int, dict, Any], None] | None = None) -> tuple[Any, Any, list[int], list]:
    """Train `members` (one static config) padded to `size` in one program; returns (state, cfgs, seeds, metrics).

    `on_chunk(chunk, metrics_of_real_members, state)` runs after every chunk; metrics are numpy (members,).
    """
    size = size or sharding.padded_size(len(members), program.mesh)
    padded = sharding.pad_list(members, size)
    seeds = [m.seed for m in padded]
    cfgs = program.configs([m.cfg for m in padded])
    state = program.init(seeds, cfgs)
    history = []
    for c in range(program.cfg.num_chunks):
        state, metrics = program.chunk(state, cfgs)
        metrics = {k: np.asarray(v)[:len(members)] for k, v in sharding.to_host(metrics).items()}
        history.append(metrics)
        if on_chunk is not None:
            on_chunk(c, metrics, state)
    return state, cfgs, seeds, history


def evaluation_results(program: Program, state, seeds, cfgs, n_real: int) -> list[dict]:
    """Per real member: `evaluation.comparison` of its validation rollouts, plus "stream": "validation"."""
    base, base_div, learned, learned_div = sharding.to_host(program.evaluate(state, seeds, cfgs))
    return [{**comparison(({k: v[i] for k, v in base.items()}, base_div[i]),
                          ({k: v[i] for k, v in learned.items()}, learned_div[i])), "stream": SELECT_STREAM}
            for i in range(n_real)]
