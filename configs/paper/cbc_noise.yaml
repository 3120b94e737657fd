# Paper run 2: the MPC expert behind CBC under pixel noise N(0, 10) (std sqrt(10) px).
# Paper claim: a feature (their #3) becomes occluded. 10 noise seeds, since one seed is anecdote.
name: cbc_noise
episodes: 10
seed: 0
controller: mpc
shield: cbc
shield_params: {gamma: 3.0, fov: false, radius_model: disc, obstacle_drift: false, metric: twist}  # the paper-exact CBC
env_config: configs/paper/_scene.yaml
env_overrides: {noise_std_px: 3.1622776601683795}
workers: 0
