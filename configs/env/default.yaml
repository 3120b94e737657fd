# Default environment of OcclusionIBVS-v0. The defaults live in occlusion_ibvs_env.config.EnvConfig;
# this file restates them for reading (a test keeps the two equal). Copy it and change what you need:
#   gym.make('OcclusionIBVS-v0', config='my.yaml', noise_std_px=0.0)
# Units: metres, seconds, degrees, pixels. Files are read strictly: each key at most once, booleans
# as bare true/false, numbers unquoted (write 1.0e-3, not 1e-3, which YAML reads as a string).

# --- camera
image_width: 640
image_height: 480
focal_px: 800.0
principal_point: null
camera_offset: [0.0, 0.0, 0.06]
camera_rpy_deg: [0.0, 0.0, -90.0]

# --- control
dt: 0.02
max_linear_speed: 0.25
max_angular_speed: 0.6
joint_rate_limit: 2.0
dls_damping: 0.002
action_space: twist   # or joint_velocity: normalized joint rates, qd = a * joint_rate_limit, executed exactly

# --- scene
desired_joint_angles_deg: [0.0, 45.0, -180.0, 0.0, 45.0, 0.0]
initial_joint_angles_deg: [-6.6, 58.8, -216.9, -8.1, 72.3, 33.1]
initial_joint_noise_deg: 2.0
clear_start: true   # redraw the episode at reset until no line of sight meets a sphere
target_distance: 0.5
target_size: 0.16
target_grid: null    # [rows, cols]: a grid over the square instead of its 4 corners
target_points: null  # or explicit [[X, Y, Z], ...] points in the desired camera frame (m)

# --- obstacle
obstacle_radius: 0.025
obstacle_start: [0.95, 0.1, 0.57]
obstacle_end: [0.95, -0.3, 0.69]
obstacle_speed: 0.05
obstacle_motion: pingpong
obstacle_start_jitter: 0.03
obstacle_speed_jitter: 0.2
# a non-empty list replaces the single obstacle_* fields above, one mapping per sphere:
#   obstacles: [{radius: 0.02, start: [0.95, 0.1, 0.57], end: [0.95, -0.3, 0.69], speed: 0.05,
#                motion: pingpong, start_jitter: 0.02, speed_jitter: 0.2}, ...]
obstacles: []

# --- measurement
noise_std_px: 3.1622776601683795  # sqrt(10): the paper's pixel variance of 10 px^2
features_from: projection  # or image: detect markers, PnP depths and the sphere in the rendered camera image
depths_from: pnp           # image mode: pnp (from the image) or exact (the paper's setting)
obstacle_drift: auto       # what the shield's obstacle_drift reads: true, estimated (Kalman), auto
image_scale: 1.0           # image mode: detection image = image_scale x (image_width x image_height)
obstacle_out_of_view: report  # projection mode: "absent" reads a sphere out of the image >10 steps as image mode does

# --- speed
step_backend: auto  # compiled (one kernel call per step) where the config allows it, else numpy; or force either

# --- episode
max_steps: 400
success_threshold_px: 5.0
terminate_on_success: false
reward_error_weight: 1.0
reward_progress_weight: 10.0
reward_occlusion_weight: 1.0
reward_success_bonus: 0.1
reward_failure_penalty: 10.0
reward_action_weight: 0.01

# --- rendering
render_width: 480
render_height: 360
