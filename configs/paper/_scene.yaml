# The paper-reproduction scene (shared by every configs/paper/*.yaml through env_config):
# the default scene made deterministic (no randomised start, no obstacle jitter), so that
# only the measurement noise differs between runs. Units: metres, degrees, pixels.
initial_joint_noise_deg: 0.0
obstacle_start_jitter: 0.0
obstacle_speed_jitter: 0.0
terminate_on_success: false
max_steps: 400
