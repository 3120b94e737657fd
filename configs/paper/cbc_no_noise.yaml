# Paper run 1: the MPC expert behind CBC with exact measurements.
# Paper claim: no occlusion, and convergence (their Fig. 2c: step 247).
name: cbc_no_noise
episodes: 1
seed: 0
controller: mpc
shield: cbc
shield_params: {gamma: 3.0, fov: false, radius_model: disc, obstacle_drift: false, metric: twist}  # the paper-exact CBC
env_config: configs/paper/_scene.yaml
env_overrides: {noise_std_px: 0.0}
workers: 1
