# PPO behind the PrCBC shield (prcbc_robust, sigma = 0.9), residual on the IBVS law. Every key
# is an agents.training.TrainConfig field; command-line flags override them. prcbc_robust, not
# the paper's prcbc (the default before 2026-12-22): behind prcbc the policies reached the goal
# but held it in 0.80-0.94 of the comparison episodes (the plain mode intervenes at the goal);
# behind prcbc_robust three seeds held 0.94-1.00 (docs/RESULTS.md, "three seeds behind
# prcbc_robust").
total_timesteps: 300000
n_envs: 8             # sub-envs of the native vector env, stepped together in this process
seed: 0
device: cpu
env_config: configs/env/default.yaml
env_overrides: {}
shield: prcbc_robust
shield_params:
  confidence: 0.9
  penalty: 0.1          # reward penalty on the shield's correction norm
residual: true
residual_scale: 0.5
ibvs_params:
  gain: 1.0
vecnormalize: true
ppo:
  learning_rate: 0.0003
  n_steps: 256         # per sub-env: 8 x 256 = a 2048-step rollout, as 2 x 1024 before
  batch_size: 256
  n_epochs: 10
  gamma: 0.98
  log_std_init: -1.0
eval_freq: 20000
eval_episodes: 5
checkpoint_freq: 50000
compare_episodes: 50
compare_seed: 10000
compare_workers: 0
# the native vector env behind the batched shield (one process); 'subproc' is one
# SubprocVecEnv worker per env, each with its own PrCBCSafetyWrapper
vec_env: native
