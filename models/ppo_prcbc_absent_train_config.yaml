total_timesteps: 300000
n_envs: 2
seed: 0
device: cpu
env_config: configs/env/default.yaml
env_overrides:
  obstacle_out_of_view: absent
shield: prcbc_robust
shield_params:
  confidence: 0.9
  penalty: 0.1
residual: true
residual_scale: 0.5
ibvs_params:
  gain: 1.0
vecnormalize: true
ppo:
  learning_rate: 0.0003
  n_steps: 1024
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
mpc_params: {}
vec_env: subproc
