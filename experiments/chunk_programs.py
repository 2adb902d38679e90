"""The programs experiments/profile_chunk.py times: each part of the trainer's vector step alone, as a jitted
`lax.scan` as long as a chunk with the trainer's shapes, dtypes and functions (method 1, component timing), and how
they are compiled and timed (best process CPU time over rounds that run every program once in turn).
"""
from __future__ import annotations

import collections
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import env as envlib
from auvjax.buffer import Transition, buffer_add, buffer_sample
from auvjax.td3 import explore, td3_update
from auvjax.trainer import ACT_DIM


# --- method 1: component programs ------------------------------------------------------------------------------

def split_keys(key, *shape):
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


# --- timing ----------------------------------------------------------------------------------------------------

def ready(tree):
    """Wait until every array leaf of `tree` is computed."""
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
    ready(args)
    wall, cpu = time.perf_counter(), time.process_time()
    out = prog.compiled(*args)
    ready(out)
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
