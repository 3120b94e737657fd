# Beyond the paper: run 3 again (PrCBC, sigma 0.8, pixel noise N(0, 10)) with the obstacle
# drift term and the cone radius. 10 noise seeds.
name: prcbc_noise_drift
episodes: 10
seed: 0
controller: mpc
shield: prcbc
shield_params: {confidence: 0.8, gamma: 3.0, radius_model: cone, obstacle_drift: true}
env_config: configs/paper/_scene.yaml
env_overrides: {noise_std_px: 3.1622776601683795}
workers: 0
