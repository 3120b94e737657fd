# PPO behind prcbc_robust as configs/train/ppo_prcbc.yaml, trained on projection features with
# the out-of-view sphere reported as an absent slot (EnvConfig.obstacle_out_of_view: absent),
# as image mode reports a sphere it has not seen: for a policy that is to run on image
# features (docs/RESULTS.md, "The shipped PPO policy on image features, diagnosed").
#   python train.py --config configs/train/ppo_prcbc_absent.yaml --out runs/train_absent
total_timesteps: 300000
n_envs: 2             # SubprocVecEnv workers, as models/ppo_prcbc_absent.zip was trained (vec_env: native
                      # with n_envs 8 and n_steps 256 implements the option too)
seed: 0
device: cpu
env_config: configs/env/default.yaml
env_overrides:
  obstacle_out_of_view: absent   # the out-of-view sphere read as image mode reads it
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
  n_steps: 1024        # per worker: 2 x 1024 = the same 2048-step rollout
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
vec_env: subproc
