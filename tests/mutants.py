"""Mutation check: each one-line mistake a tired person makes, applied to a copy of the tree, must fail its test.

    python tests/mutants.py [INDEX ...]

Copies the repository (without .venv, runs, .git) to a temporary folder, applies one mutation at a time, runs
the test that exists to catch it (with the copy first on PYTHONPATH) and prints CAUGHT or MISSED. Not collected by
pytest (it runs one test per mutation); run it after changing a test or the code a mutation names.
"""
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

SRC = Path(__file__).resolve().parents[1]
# (file, original text, mutated text, the mistake, the test that must fail)
MUT = [
    ('auvjax/trainer.py',
     'state = init.out_info if init is not None else jax.eval_shape(trainer.init, key, cfg)',
     'state = jax.eval_shape(trainer.init, key, cfg)',
     'an executable-cache hit that traces init for the state shape',
     'tests/test_programs.py::test_trainer_hit_traces_nothing_and_matches'),
    ('auvjax/programs.py',
     'parts = [name, repr(tree), ',
     'parts = [name, ',
     'an executable-cache key without the static config', 'tests/test_programs.py::test_key_follows_what_shapes_the_program'),
    ('auvjax/programs.py',
     '            if served:\n',
     '            if False:\n',
     'an executable JAX\'s cache served stored (it serializes without its kernels)',
     'tests/test_programs.py::test_a_program_jax_served_is_not_stored'),
    ('auvjax/bench.py',
     'files.write_json(path, report if peers is None else {**report, "peers": peers})',
     'files.write_json(path, report)',
     'bench train dropping the peer benchmark\'s part of the time-to-quality JSON',
     'tests/test_bench.py::test_ttq_json_keeps_the_peer_benchmarks_part'),
    ('experiments/fresh_seeds.py',
     'cfg, key = policy.config, stream_key(seed, "test")',
     'cfg, key = policy.config, stream_key(seed, "validation")',
     'fresh seeds read off the validation stream', 'tests/test_fresh_seeds.py::test_rows_fly_the_runs_own_test_scenarios'),
    ('experiments/fresh_seeds.py',
     'sims = {"L": sim, "dob": sim.replace(controller=sim.controller.replace(**DOB)), "oracle": oracle_sim(sim)}',
     'sims = {"L": sim, "dob": sim, "oracle": oracle_sim(sim)}',
     'the baseline row flown by L',
     'tests/test_fresh_seeds.py::test_the_baseline_is_the_tuned_dob_and_the_goal_reads_the_oracle'),
    ('experiments/fresh_seeds.py',
     'lrl["control_rate"][a] / oracle["control_rate"][a]',
     'lrl["control_rate"][a] / rows["L"]["control_rate"][a]',
     'the goal\'s rate ratio against L, not the oracle',
     'tests/test_fresh_seeds.py::test_the_baseline_is_the_tuned_dob_and_the_goal_reads_the_oracle'),
    ('auvjax/nstep.py',
     'emit = live_all & ((age == n)[:, None] | ended[None])',
     'emit = live_all & (age == n)[:, None]',
     'n-step window not flushed at an episode\'s end', 'tests/test_nstep.py::test_the_window_emits_exactly_the_reference_transitions'),
    ('auvjax/nstep.py',
     'live_all[:-1] & ~ended[None]',
     'live_all[:-1]',
     'n-step rows carried into the next episode', 'tests/test_nstep.py::test_the_window_emits_exactly_the_reference_transitions'),
    ('auvjax/nstep.py',
     'powers = jnp.asarray(gamma, win.ret.dtype) ** age.astype(win.ret.dtype)',
     'powers = jnp.asarray(gamma, win.ret.dtype) ** (age - 1).astype(win.ret.dtype)',
     'n-step discount gamma^(m-1) for gamma^m', 'tests/test_nstep.py::test_the_window_emits_exactly_the_reference_transitions'),
    ('auvjax/trainer.py',
     'terminated | truncated | done, valid, c.td3.gamma)',
     'terminated, valid, c.td3.gamma)',
     'n-step window flushed at terminations only',
     'tests/test_nstep.py::test_the_trainer_stores_the_n_step_sums_of_its_one_step_transitions'),
    ('auvjax/td3.py',
     'step_next_obs = batch.next_obs if batch.step_next_obs is None else batch.step_next_obs',
     'step_next_obs = batch.next_obs',
     'CAPS handed the n-step next observation', 'tests/test_nstep.py::test_caps_temporal_term_reads_the_one_step_next_observation'),
    ('auvjax/td3.py',
     'discount = config.gamma if batch.discount is None else batch.discount',
     'discount = config.gamma',
     'the n-step batch discount ignored', 'tests/test_nstep.py::test_the_critic_target_uses_the_batch_discount'),
    ('auvjax/trainer.py',
     'warm_action = jax.random.uniform(k_warm, policy_action.shape, policy_action.dtype, -1.0, 1.0)',
     'warm_action = jax.random.uniform(k_warm, policy_action.shape, policy_action.dtype)',
     'uniform warm-up drawn one-sided, U[0, 1]',
     'tests/test_train.py::test_uniform_warmup_stores_uniform_actions_then_the_policy'),
    ('auvjax/trainer.py',
     'if cfg.warmup_action == "uniform":',
     'if cfg.warmup_action == "never":',
     'warmup_action uniform ignored',
     'tests/test_train.py::test_uniform_warmup_stores_uniform_actions_then_the_policy'),
    ('auvjax/td3.py',
     'Actor(config.actor_hidden, act_dim, config.actor_init == "near-zero")',
     'Actor(config.actor_hidden, act_dim)',
     'actor_init default ignored', 'tests/test_td3.py::test_actor_default_init_is_not_a_no_op'),
    ('auvjax/env.py',
     'nominal_rate = (meas.tau_nominal - state.meas.tau_nominal) / unit',
     'nominal_rate = (state.meas.tau_nominal - state.meas.tau_nominal) / unit',
     'nominal-rate penalty on the same sample twice',
     'tests/test_smoothness.py::test_nominal_rate_penalty_is_the_squared_change_of_the_nominal_tau_the_step_causes'),
    ('auvjax/closed_loop.py',
     'z_obs = observer.update(model, z_obs, meas.nu, saturate(tau_cmd,',
     'z_obs = observer.update(model, z_obs, meas.nu, saturate(meas.tau_nominal,',
     'observer fed the nominal tau without the compensation',
     'tests/test_observation.py::test_disturbance_estimate_rides_beside_the_law_and_tracks_the_disturbance'),
    ('auvjax/closed_loop.py',
     '        if kind == "dob":\n            tau = tau - d_hat',
     '        if d_hat is not None:\n            tau = tau - d_hat',
     'the observation\'s estimate also fed into the nominal law',
     'tests/test_observation.py::test_disturbance_estimate_rides_beside_the_law_and_tracks_the_disturbance'),
    ('auvjax/checkpoint.py',
     'raw.update({k: None for k in template if k not in raw and template[k] is None})',
     'pass',
     'a checkpoint older than an optional field refused',
     'tests/test_resume.py::test_a_checkpoint_older_than_an_optional_field_restores'),
    ('auvjax/td3.py',
     'q1_params = {"params": jax.tree.map(lambda p: p[0], critic_params["params"]["ensemble"])}',
     'q1_params = {"params": jax.tree.map(lambda p: p[1], critic_params["params"]["ensemble"])}',
     'actor loss on Q2', 'tests/test_td3.py::test_actor_gradient_is_that_of_the_chosen_q_of_the_updated_critic'),
    ('auvjax/td3.py',
     'if config.actor_q == "q1":',
     'if config.actor_q == "nope":',
     'actor loss on min(Q1,Q2) where Q1 was asked', 'tests/test_td3.py::test_actor_gradient_is_that_of_the_chosen_q_of_the_updated_critic'),
    ('auvjax/td3.py',
     'q = jnp.minimum(*critic.apply(critic_params, batch.obs, a))',
     'q = q1_apply(config, critic_params, batch.obs, a)',
     'actor_q min ignored', 'tests/test_td3.py::test_actor_gradient_is_that_of_the_chosen_q_of_the_updated_critic'),
    ('auvjax/td3.py',
     'q = q1_apply(config, critic_params, batch.obs, a)',
     'q = q1_apply(config, state.critic_params, batch.obs, a)',
     'actor loss on the pre-update critic', 'tests/test_td3.py::test_actor_gradient_is_that_of_the_chosen_q_of_the_updated_critic'),
    ('auvjax/td3.py',
     'every_step = config.target_update == "critic-every-step"',
     'every_step = False',
     'target_update critic-every-step ignored', 'tests/test_td3.py::test_critic_target_every_step'),
    ('auvjax/trainer.py',
     'reset_where(env_state.loop.diverged,',
     'reset_where(env_state.loop.diverged & False,',
     'reset_diverged resets nothing', 'tests/test_train.py::test_reset_diverged_replaces_a_diverged_environment_at_once'),
    ('auvjax/td3.py',
     'keep_if(critic_ok,',
     'keep_if(True,',
     'non-finite critic update applied', 'tests/test_td3.py::test_non_finite_updates_never_reach_the_parameters'),
    ('auvjax/trainer.py',
     'next_obs, terminated.astype(obs.dtype), valid)',
     'next_obs, (terminated | truncated).astype(obs.dtype), valid)',
     'terminal = terminated | truncated', 'tests/test_train.py::test_stored_terminals_rewards_and_validity'),
    ('auvjax/trainer.py',
     'next_obs, terminated.astype(obs.dtype), valid)',
     'next_obs, jnp.zeros_like(reward), valid)',
     'terminal = 0', 'tests/test_train.py::test_stored_terminals_rewards_and_validity'),
    ('auvjax/trainer.py',
     'next_obs, terminated.astype(obs.dtype), valid)',
     'next_obs, terminated.astype(obs.dtype))',
     'validity mask dropped', 'tests/test_train.py::test_stored_terminals_rewards_and_validity'),
    ('auvjax/trainer.py',
     'buf = buffer_add(ts.buffer, obs, action, reward,',
     'buf = buffer_add(ts.buffer, obs, action, -reward,',
     'reward sign flipped', 'tests/test_train.py::test_stored_terminals_rewards_and_validity'),
    ('auvjax/trainer.py',
     'policy_action = explore(k_act, c.td3,',
     'policy_action = explore(k_act, c.td3.replace(expl_noise=0.0),',
     'exploration noise off', 'tests/test_train.py::test_exploration_noise_on_the_policy_and_in_warmup'),
    ('auvjax/checkpoint.py',
     'raw["agent"]["actor_params"]',
     'raw["agent"]["target_actor_params"]',
     'load_policy returns the target actor', 'tests/test_train.py::test_run_writes_outputs_and_load_policy_matches'),
    ('auvjax/evaluation.py',
     'learned = learned_rollout(env_cfg, td3_cfg, sim, num_rollouts)(key, actor_params)',
     'learned = learned_rollout(env_cfg, td3_cfg, sim, num_rollouts)(jax.random.fold_in(key, 1), actor_params)',
     'L and LRL on different keys', 'tests/test_train.py::test_L_and_LRL_are_evaluated_on_the_same_scenarios'),
    ('auvjax/train.py',
     'state = checkpoint.restore(out, state)',
     'state = state',
     'resume restores nothing', 'tests/test_resume.py::test_interrupted_after_a_chunk_resumes_bit_for_bit'),
    ('auvjax/train.py',
     'save_buffer: bool = True,',
     'save_buffer: bool = False,',
     'buffer not saved by default', 'tests/test_resume.py::test_interrupted_after_a_chunk_resumes_bit_for_bit'),
    ('auvjax/train.py',
     '        _truncate_log(out / METRICS, done)\n',
     '',
     'log not truncated on resume', 'tests/test_resume.py::test_kill_between_log_and_checkpoint_leaves_no_duplicate_line'),
    ('auvjax/checkpoint.py',
     'if hashlib.sha256(payload).hexdigest().encode() != digest:',
     'if False:',
     'checksum never checked', 'tests/test_resume.py::test_a_broken_run_folder_is_one_line_and_exit_2'),
    ('auvjax/train.py',
     '        config.check_fields(cfg, TrainConfig())\n',
     '',
     'resumed config not validated', 'tests/test_resume.py::test_a_broken_run_folder_is_one_line_and_exit_2'),
    ('auvjax/trainer.py',
     'jax.random.normal(k_warm, policy_action.shape,\n                                                                        policy_action.dtype)',
     'jax.random.normal(k_warm, policy_action.shape)',
     'untyped warm-up noise', 'tests/test_resume.py::test_training_with_x64_enabled'),
]


def main(only: list[str]) -> int:
    """Apply the mutations (all, or those whose index is in `only`); 1 if any was missed."""
    results = []
    for i, (path, old, new, name, test) in enumerate(MUT):
        if only and str(i) not in only:
            continue
        dst = Path(tempfile.mkdtemp(prefix="auvjax-mutant-")) / "tree"
        shutil.copytree(SRC, dst, ignore=shutil.ignore_patterns(".venv", "runs", ".git", "*.egg-info", "__pycache__"))
        text = (dst / path).read_text()
        if old not in text:
            raise SystemExit(f"mutation {i} ({name}): {old!r} is no longer in {path}; update MUT")
        (dst / path).write_text(text.replace(old, new))
        env = {**os.environ, "PYTHONPATH": str(dst)}
        r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", test],
                           cwd=dst, env=env, capture_output=True, text=True)
        caught = r.returncode != 0
        shutil.rmtree(dst.parent, ignore_errors=True)
        results.append((name, caught))
        print(f"{'CAUGHT' if caught else 'MISSED'}  {name}  ({test})", flush=True)
    print(sum(c for _, c in results), "of", len(results), "caught")
    return int(not all(c for _, c in results))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
