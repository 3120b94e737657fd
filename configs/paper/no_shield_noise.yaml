# Control run: the same scene and noise with no shield. It must be occluded, or the other
# runs prove nothing.
name: no_shield_noise
episodes: 10
seed: 0
controller: mpc
shield: none
env_config: configs/paper/_scene.yaml
env_overrides: {noise_std_px: 3.1622776601683795}
workers: 0
