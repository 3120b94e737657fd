# Paper's 50-trial run: 5 obstacle start positions x 10 noise seeds, PrCBC at sigma = 0.9.
# Episode i uses reset_options[i % 5] and seed i, so each start position meets 10 seeds.
# Paper claim: the mean and variance of Dis stay above 0 in every trial.
name: prcbc_50_trials
episodes: 50
seed: 0
controller: mpc
shield: prcbc
shield_params: {confidence: 0.9}
env_config: configs/paper/_scene.yaml
env_overrides: {noise_std_px: 3.1622776601683795}
reset_options:
  - {obstacle_start: [0.85, 0.05, 0.63]}
  - {obstacle_start: [0.85, 0.08, 0.64]}
  - {obstacle_start: [0.82, 0.02, 0.62]}
  - {obstacle_start: [0.88, 0.06, 0.65]}
  - {obstacle_start: [0.80, 0.10, 0.63]}
workers: 0
