# OcclusionIBVS-Random-v0: the scene's overrides of the defaults (configs/env/default.yaml),
# restated from occlusion_ibvs_env.scenes.RandomScene.scene_overrides (a test keeps them equal).
# gym.make('OcclusionIBVS-Random-v0') applies them; so does EnvConfig.from_yaml on this file.
# The episode's target pose, start pose and obstacles are drawn at reset (see RandomScene).
initial_joint_noise_deg: 3.0
obstacles:
- radius: 0.025
  start: [0.95, 0.1, 0.57]
  end: [0.95, -0.3, 0.69]
  speed: 0.05
  motion: pingpong
  start_jitter: 0.0
  speed_jitter: 0.0
- radius: 0.025
  start: [0.95, 0.1, 0.57]
  end: [0.95, -0.3, 0.69]
  speed: 0.05
  motion: pingpong
  start_jitter: 0.0
  speed_jitter: 0.0
- radius: 0.025
  start: [0.95, 0.1, 0.57]
  end: [0.95, -0.3, 0.69]
  speed: 0.05
  motion: pingpong
  start_jitter: 0.0
  speed_jitter: 0.0
