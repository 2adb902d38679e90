"""Hyperparameter sweeps as one jitted, vmapped, sharded program: `python -m auvjax.sweep [flags]`.

A sweep trains a population of members: every point of a grid (`--grid NAME=V1,V2,...`, repeatable; the grid is
the Cartesian product) combined with every random sample (`--random NAME=DIST:LOW:HIGH`, `--num-samples N`, drawn
reproducibly from `--sample-seed`), each with `--seeds` training seeds. Swept names are config field names (as in
`python -m auvjax.train --help`, e.g. actor_lr, critic_lr, expl_noise, policy_noise, xi, gamma, q_weight,
r_weight, eps_mass, eps_damp, sin_amp); every train config flag (`--episodes 40`, ...) and `--preset` set the base
every member starts from. Example:

    python -m auvjax.sweep --preset tiny --grid actor_lr=1e-3,5e-3 --grid gamma=0.9,0.95 --seeds 3
    python -m auvjax.sweep --preset paper --random critic_lr=loguniform:1e-4:1e-2 --num-samples 8 --seeds 2
    python -m auvjax.sweep --spec sweep.json

Values: tuple fields take `a/b/c` (or one value for all axes), e.g. `--grid q_weight=1,2/2/1`. Distributions:
`uniform:LOW:HIGH`, `loguniform:LOW:HIGH` (LOW > 0), `choice:V1:V2:...`; for tuple fields one variate moves all
components together between LOW and HIGH (e.g. `sin_amp=uniform:50/150/5:200/600/20`).

Traced versus static fields. Members differing only in traced fields (learning rates live in the optimiser
state, so they are traced too) run as ONE program: their configs are stacked leaf by leaf and
`jax.vmap(trainer.chunk)` trains them together, one jitted call per chunk (one progress bar for the sweep,
per-member metrics appended to curves.jsonl). Static fields (network sizes, batch_size, num_envs, buffer_size,
observation, ...) shape the program: `--grid` and `--random` refuse them; `--static-grid NAME=V1,V2` sweeps them as
an outer Python loop over a few compiled programs. `--members-per-program K` splits a large population into
programs of at most K members (they reuse one compilation).

The spec file (`--spec FILE`, strict JSON, UTF-8) holds the same things; flags given on the command line win:

    {"preset": "tiny", "base": {"episodes": 4}, "grid": {"actor_lr": [1e-3, 5e-3], "q_weight": [[1, 1, 1], 2]},
     "random": {"critic_lr": "loguniform:1e-4:1e-2"}, "num_samples": 4, "static_grid": {"batch_size": [16, 32]},
     "seeds": 2, "seed": 0, "sample_seed": 0, "members_per_program": 64, "select": "mse"}

A key of the wrong type or out of range (seeds: a count from 1 to 1,000,000 or a list of distinct seeds from 0 to
2**31 - 1; at most 1,000,000 members in all) is one line naming it and the range, with exit code 2.

Devices. The population axis is sharded over the devices (`auvjax.sharding`: a 1-D Mesh named `pop`,
`jax.shard_map` with PartitionSpec('pop')), padded to a multiple of the device count (padding members are copies
that never reach the outputs). By default that is every device, with a CPU split into one device per core
(`sharding.host_cores()`); `--devices K` takes the first K (on a CPU: the host split into K). Several processes
(hosts): start the same command in every process with `--distributed`, which calls `jax.distributed.initialize()`
before jax touches a device (CPU collectives over gloo); the coordinator comes from `--coordinator-address
HOST:PORT --num-processes N --process-id I` (or JAX_COORDINATOR_ADDRESS), or is detected on SLURM / Open MPI, and
each process keeps the devices it has. `--coordinator-timeout S` (default 120) bounds the wait for every process
to join: after it, one line and exit 2. Every process builds the same member list and trains its block of the
population; process 0 alone writes the outputs. A one-member sweep is not split over the environment batch (it
runs one padded copy per device). Sharded and unsharded runs agree to ~1e-6 (relative) over a tiny run, not
bit for bit: XLA compiles the per-device block of members with different fusion and vectorisation than the whole
batch, and the same holds for a vmapped member against that member trained alone. Over a full training TD3
amplifies that rounding like a change of seed: compare members only across runs on the same device count.

Memory. Before allocating, the population's replay buffers (buffer_size * (2 obs_dim + act_dim + 2) * 4 bytes per
member; n-step returns add obs_dim + 1 columns) and the rest of its train state (from `jax.eval_shape` of init) are
compared with the memory available (host memory on CPU, `memory_stats()['bytes_limit']` less bytes in use per
accelerator; `--max-memory-gb` overrides it); a population that does not fit is refused with exit 2 and a suggestion.

Evaluation: three disjoint key streams per seed (`auvjax.streams`). Training draws come from the seed's train
stream. Every member is evaluated on its seed's VALIDATION stream (`evaluation.compare`'s layout: the member's
config, eval_rollouts rollouts of eval_horizon seconds, L and LRL on the same scenarios, here vmapped over the
population); only those numbers choose. A member's score is the mean over x, y, psi of its paired median MSE
reduction (1 - median of the per-scenario ratios LRL/L over the scenarios neither diverged on; whole horizon with
`--select mse`, steady window with `steady`). The settings (hyperparameter points) rank by the fewest extra
diverged validation rollouts (LRL beyond L), then the highest mean score over their seeds, each with the median,
the mean and its exact Student-t 95% CI over the seeds; every setting's per-seed score differences to the best
setting (paired by seed) give a CI too, and a setting whose CI includes 0 is marked `indistinguishable_from_best`:
its rank is noise (`auvjax.sweep.ranking`). The best member is the best setting's best seed. That winner alone is
then re-evaluated with `evaluation.compare` on its seed's TEST stream, never looked at before: the reported
numbers.

Outputs (`--out DIR`; checked before any training: a file, a path under a file, a read-only or full location is
one line and exit 2; the folder is locked while the sweep runs, and a folder holding a sweep is refused unless
`--overwrite`; every file is written atomically, every JSON is strict (non-finite numbers as null, non-finite
config values as "inf" as in config.json)): members.csv and members.json (one row per member, validation
numbers, `eval_stream`: swept values, seed, score, per-axis MSE and steady MSE of L and LRL, their outcome counts
(`L_tracked`, `L_heading_lost`, `L_diverged`, `LRL_...`), control rates (`L_control_rate_*`,
`LRL_control_rate_*`) and the compensator's saturation fraction (`LRL_saturation_*`), the unpaired reductions of
the means (`red_mse_*`, `red_steady_*`), the paired count `paired_n` and median reductions (`red_median_*`,
`red_median_steady_*`), last-chunk training reward, training divergences, train_seconds_per_member = its
program's wall time, compilation included, over its members, and its setting's `setting_rank` and
`indistinguishable_from_best`; members.json adds the full evaluation under `eval`), settings.csv and
settings.json (one row per setting, ranked: `rank`, swept values, `seeds`, `extra_diverged`, `score_mean`,
`score_median`, `score_ci95` (half-width), `score_low`/`score_high`, the difference to the best `diff_mean`,
`diff_ci95`, `diff_low`/`diff_high`, `diff_n`, `diff_paired`, `indistinguishable_from_best` (None: no CI, one
seed), mean reductions `red_*`), curves.jsonl (per chunk, per member), actors.msgpack (every member's final actor
parameters), best_config.json and an identical config.json (so `checkpoint.load_config(DIR, TrainConfig())`
rebuilds the best member's config), best/ (a run folder: config.json, run.json, the best member's final state as
checkpoint.msgpack without the replay buffer, eval.json: its TEST stream evaluation; `checkpoint.load_policy(
DIR/best)` works), reduction.png (the validation paired median MSE ratio LRL/L, log axis, per axis x / y / psi
against each swept hyperparameter: every seed a dot, each setting's median a bar, the best setting in red; log x
axes for log-uniform draws and for grids of positive values spanning 10x or more) and sweep.json (the resolved
sweep, `select_stream` and `report_stream`, and `ranking`: the criterion, the best setting and member, the
settings indistinguishable from it).
"""
from auvjax.sweep.cli import format_summary, main, parse
from auvjax.sweep.members import Member, expand, programs
from auvjax.sweep.memory import member_memory
from auvjax.sweep.outputs import OUTPUTS
from auvjax.sweep.plot import plot_ratio
from auvjax.sweep.population import Program, stack_configs, train_population, unstack_config
from auvjax.sweep.ranking import member_row, rank_settings, score, select_best
from auvjax.sweep.run import SweepResult, run_sweep
from auvjax.sweep.spec import Distribution, Fields, SweepSpec

__all__ = ["Distribution", "Fields", "Member", "OUTPUTS", "Program", "SweepResult", "SweepSpec", "expand",
           "format_summary", "main", "member_memory", "member_row", "parse", "plot_ratio", "programs",
           "rank_settings", "run_sweep", "score", "select_best", "stack_configs", "train_population",
           "unstack_config"]
