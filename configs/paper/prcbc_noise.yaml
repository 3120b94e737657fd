# Paper run 3: the MPC expert behind the paper's PrCBC (sigma = 0.8) under pixel noise N(0, 10).
# Paper claim: no occlusion, and convergence by step 400. 10 noise seeds.
name: prcbc_noise
episodes: 10
seed: 0
controller: mpc
shield: prcbc
shield_params: {confidence: 0.8, gamma: 3.0, fov: false, radius_model: disc, obstacle_drift: false, metric: twist}  # paper-exact
env_config: configs/paper/_scene.yaml
env_overrides: {noise_std_px: 3.1622776601683795}
workers: 0
