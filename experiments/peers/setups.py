"""The two setups of the peer benchmark (experiments/bench_peers.py): sbx's TD3 arguments read from auvjax's config,
and what still differs between them.

Differences between the two setups (also written into the JSON and the .md, `DIFFERENCES`):
- episode resets: auvjax resets all 64 environments together every episode and freezes a diverged one (its
  transitions are never stored) until then; the adapter resets an environment as soon as it diverges or reaches the
  time limit, so after a divergence it starts a fresh 200-step episode at once and the environments' episode
  clocks drift apart (not with `--sbx-common-clock`). The budget in vector steps is the same.
- non-finite transitions: auvjax's buffer never admits a transition with a non-finite observation, action or
  reward; SB3's buffer stores everything, so the adapter replaces non-finite entries of a terminal observation by 0
  (+-1e6 for infinities) and a non-finite reward by -2 x diverge_penalty (the largest cost a step can have); the
  count is reported (`sanitized_transitions`).
- warm-up: both run `warmup_steps` vector steps without updates; auvjax acts with clip(N(0, expl_noise^2)) (the
  nominal law plus exploration noise), SB3 with uniform random actions in [-1, 1]^3 (full-scale compensation).
- target networks: auvjax soft-updates the target actor and critics on the delayed actor steps only (every
  policy_delay critic updates, as in the TD3 paper); sbx after every critic update (the same tau, twice as often;
  auvjax's `target_update every-step` does the same).
- actor loss: auvjax -min(Q1, Q2)(s, pi(s)) with the preset's actor_q min (-Q1(s, pi(s)), the TD3 paper's, with
  actor_q q1); sbx -min(Q1, Q2)(s, pi(s)).
- critic loss: auvjax MSE(Q1, y) + MSE(Q2, y); sbx half of that (Adam is nearly invariant to the scale, but the
  gradient clip then acts on a gradient half as large; auvjax's `critic_loss half` does the same).
- gradient clip: sbx's TD3 has no max_grad_norm; the preset's global-norm clip is applied through sbx's own
  `optimizer_class` hook (optax.chain(clip_by_global_norm, adam), one per network, as auvjax clips each network
  apart); `--sbx-no-grad-clip` runs stock Adam.
- CAPS smoothness terms (caps_temporal, caps_spatial, caps_sigma): not in sbx; left out of its actor loss.
- non-finite updates: auvjax skips a TD3 step whose loss or gradient is not finite; sbx applies every step.
- actor output layer: auvjax initialises it near zero (an untrained compensator is a no-op); sbx uses flax's
  default initialisation.
- replay buffer: auvjax one device-resident ring of buffer_size transitions, two minibatches drawn per vector
  step; SB3 a host (NumPy) buffer of buffer_size // num_envs rows x num_envs columns, one draw of 2 x batch_size
  split in two, sampled with NumPy's global generator and moved to JAX every vector step.
- data path: auvjax runs a whole chunk (acting, stepping, storing, updating) as one jitted `lax.scan`; sbx
  crosses between Python, NumPy, torch (the buffer's samples) and JAX several times every vector step.
- randomness: both draw their environments from the seed's train stream, but consume it differently, so the
  training scenarios differ; sbx's network initialisation and noise come from its own seed (`TD3(seed=seed)`).
"""
from __future__ import annotations

from auvjax.config import config_to_dict
from auvjax.trainer import ACT_DIM, TrainConfig

DIFFERENCES = (
    ("episode resets", "all environments reset together every episode; a diverged one is frozen (its transitions "
     "never stored) until then", "an environment is reset as soon as it diverges or reaches the time limit (SB3 "
     "VecEnv auto-reset), so episode clocks drift apart; same budget in vector steps"),
    ("non-finite transitions", "never stored", "stored with non-finite terminal-observation entries replaced by 0 "
     "(+-1e6 for infinities) and a non-finite reward by -2 x diverge_penalty; counted (sanitized_transitions)"),
    ("warm-up", "warmup_steps vector steps with clip(N(0, expl_noise^2)) actions (nominal law plus noise)",
     "learning_starts = warmup_steps x num_envs transitions with uniform random actions in [-1, 1]^3"),
    ("target networks", "soft-updated on the delayed actor steps (every policy_delay critic updates)",
     "soft-updated after every critic update (same tau)"),
    ("actor loss", "-Q1(s, pi(s))", "-min(Q1, Q2)(s, pi(s))"),
    ("critic loss", "MSE(Q1, y) + MSE(Q2, y)", "0.5 x (MSE(Q1, y) + MSE(Q2, y))"),
    ("gradient clip", "global norm max_grad_norm per network", "no TD3 option; applied through the policy's "
     "optimizer_class (optax.chain(clip_by_global_norm, adam)) unless --sbx-no-grad-clip"),
    ("CAPS smoothness terms", "caps_temporal, caps_spatial, caps_sigma in the actor loss", "not available: left out"),
    ("non-finite updates", "skipped (parameters keep their last finite values)", "applied"),
    ("actor output layer", "initialised near zero (an untrained compensator is a no-op)", "flax default init"),
    ("replay buffer", "one device-resident ring of buffer_size transitions; two minibatches per vector step",
     "host NumPy buffer of buffer_size // num_envs rows x num_envs columns; one draw of 2 x batch_size split in two"),
    ("data path", "a whole chunk is one jitted lax.scan", "Python, NumPy, torch and JAX every vector step"),
    ("randomness", "environments from the seed's train stream", "environments from the seed's train stream, "
     "consumed differently (other training scenarios); networks and noise from TD3(seed=seed)"),
)
NOT_IN_SBX = ("caps_temporal", "caps_spatial", "caps_sigma")  # TD3Config fields sbx has no counterpart for
COMMON_CLOCK = ("an environment is reset as soon as it diverges, and all are truncated together at the common "
                "episode boundary (--sbx-common-clock: auvjax's clock with reset_diverged)")


def differences(cfg: TrainConfig, common_clock: bool = False) -> list[tuple[str, str, str]]:
    """DIFFERENCES with auvjax's side read from `cfg` where the config can change it (the critic the actor ascends,
    the target schedule, the critic loss's scale, the clip and CAPS weights, the warm-up's actions, the actor's
    output init and the resets; options absent from the config read as their defaults), and sbx's resets on the
    common clock when `common_clock`."""
    td3 = cfg.td3
    target_update = getattr(td3, "target_update", "delayed")
    caps = (td3.caps_temporal, td3.caps_spatial)
    own = {"actor loss": "-min(Q1, Q2)(s, pi(s)) (actor_q min)" if getattr(td3, "actor_q", "q1") == "min" else None,
           "warm-up": "warmup_steps vector steps with uniform actions in [-1, 1]^3 (warmup_action uniform)"
                      if getattr(cfg, "warmup_action", "noise") == "uniform" else None,
           "actor output layer": "flax default init (actor_init default)"
                                 if getattr(td3, "actor_init", "near-zero") == "default" else None,
           "episode resets": "all environments reset together every episode; a diverged one is reset at once with a "
                             "fresh scenario (reset_diverged)" if getattr(cfg, "reset_diverged", False) else None,
           "target networks": {"critic-every-step": "target critic after every critic update, target actor on the "
                                                     "delayed actor steps (target_update critic-every-step)",
                               "every-step": "both soft-updated after every critic update, before the delayed actor "
                                             "step (target_update every-step)"}.get(target_update),
           "critic loss": "0.5 x (MSE(Q1, y) + MSE(Q2, y)) (critic_loss half)"
                          if getattr(td3, "critic_loss", "sum") == "half" else None,
           "gradient clip": "none (max_grad_norm 0)" if td3.max_grad_norm <= 0 else None,
           "CAPS smoothness terms": "off (caps_temporal and caps_spatial 0)" if not any(caps) else None}
    theirs = {"episode resets": COMMON_CLOCK if common_clock else None}
    return [(topic, own.get(topic) or left, theirs.get(topic) or right) for topic, left, right in DIFFERENCES]


def difference_rows(cfg: TrainConfig, common_clock: bool = False) -> list[dict]:
    """`differences(cfg, common_clock)` as the report's rows (topic, auvjax's side, sbx's side)."""
    return [{"topic": topic, "auvjax": left, "sbx": right} for topic, left, right in differences(cfg, common_clock)]


def sbx_hyperparameters(cfg: TrainConfig, grad_clip: bool = True, common_clock: bool = False) -> dict:
    """sbx TD3's arguments for `cfg` (plain data: no sbx import), plus the budget and what sbx cannot take;
    `episode_clock` "common" only with `common_clock` (absent: SB3's own clock per environment, as in the reports
    made before the option)."""
    td3, n = cfg.td3, cfg.num_envs
    clock = {"episode_clock": "common"} if common_clock else {}
    return {
        "td3_kwargs": {"learning_rate": td3.actor_lr, "qf_learning_rate": td3.critic_lr,
                       "buffer_size": cfg.buffer_size, "learning_starts": cfg.warmup_steps * n,
                       "batch_size": td3.batch_size, "tau": td3.xi, "gamma": td3.gamma, "train_freq": [1, "step"],
                       "gradient_steps": cfg.updates_per_step, "policy_delay": td3.policy_delay,
                       "target_policy_noise": td3.policy_noise, "target_noise_clip": td3.noise_clip},
        "policy_kwargs": {"net_arch": {"pi": list(td3.actor_hidden), "qf": list(td3.critic_hidden)},
                          "n_critics": 2, "layer_norm": bool(getattr(td3, "critic_layer_norm", False))},
        "action_noise": {"kind": "NormalActionNoise", "mean": [0.0] * ACT_DIM, "sigma": [td3.expl_noise] * ACT_DIM},
        "grad_clip_global_norm": td3.max_grad_norm if grad_clip and td3.max_grad_norm > 0 else None,
        "num_envs": n,
        "total_vector_steps": cfg.total_steps,
        "total_timesteps": cfg.total_steps * n,
        "chunk_timesteps": cfg.chunk_steps * n,
        "not_in_sbx": {name: getattr(td3, name) for name in NOT_IN_SBX},
        **clock,
    }


def auvjax_hyperparameters(cfg: TrainConfig) -> dict:
    """auvjax's TD3 config and loop sizes, as plain data."""
    return {"td3": config_to_dict(cfg.td3), "num_envs": cfg.num_envs, "episodes": cfg.episodes,
            "episode_steps": cfg.env.episode_steps, "warmup_steps": cfg.warmup_steps,
            "updates_per_step": cfg.updates_per_step, "buffer_size": cfg.buffer_size,
            "total_vector_steps": cfg.total_steps, "chunk_vector_steps": cfg.chunk_steps}


def clipped_adam(max_norm: float):
    """An sbx `optimizer_class`: optax Adam after a global-norm gradient clip at `max_norm`."""
    import optax

    def make(learning_rate, **kwargs):
        """The optimizer sbx's policy asks for (`optimizer_class(learning_rate=..., **optimizer_kwargs)`)."""
        return optax.chain(optax.clip_by_global_norm(max_norm), optax.adam(learning_rate, **kwargs))

    return make
