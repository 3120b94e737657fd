# Paper's 50-trial run: 5 obstacle start positions x 10 noise seeds, PrCBC at sigma = 0.9.
# Episode i uses reset_options[i % 5] and seed i, so each start position meets 10 seeds.
# Paper claim: the mean and variance of Dis stay above 0 in every trial.
name: prcbc_50_trials
episodes: 50
seed: 0
controller: mpc
shield: prcbc
shield_params: {confidence: 0.9, gamma: 3.0, fov: false, radius_model: disc, obstacle_drift: false, metric: twist}  # paper-exact
env_config: configs/paper/_scene.yaml
env_overrides: {noise_std_px: 3.1622776601683795}
reset_options:
  - {obstacle_start: [0.95, 0.10, 0.57]}
  - {obstacle_start: [0.95, 0.12, 0.55]}
  - {obstacle_start: [0.90, 0.08, 0.58]}
  - {obstacle_start: [1.00, 0.10, 0.56]}
  - {obstacle_start: [0.95, 0.14, 0.60]}
workers: 0
