# Beyond the paper: run 1 again with the shield this library recommends for a moving
# obstacle: the obstacle's image drift in dh/dt and the cone radius (conservative w.r.t. 3-D).
name: cbc_no_noise_drift
episodes: 1
seed: 0
controller: mpc
shield: cbc
shield_params: {gamma: 3.0, radius_model: cone, obstacle_drift: true}
env_config: configs/paper/_scene.yaml
env_overrides: {noise_std_px: 0.0}
workers: 1
