# OcclusionIBVS-Multi-v0: the scene's overrides of the defaults (configs/env/default.yaml),
# restated from occlusion_ibvs_env.scenes.MultiScene.scene_overrides (a test keeps them equal).
# gym.make('OcclusionIBVS-Multi-v0') applies them; so does EnvConfig.from_yaml on this file.
target_grid: [3, 3]
obstacles:
- radius: 0.02
  start: [0.95, 0.1, 0.57]
  end: [0.95, -0.3, 0.69]
  speed: 0.05
  motion: pingpong
  start_jitter: 0.02
  speed_jitter: 0.2
- radius: 0.03
  start: [1.0, -0.09, 0.85]
  end: [1.0, -0.09, 0.45]
  speed: 0.04
  motion: pingpong
  start_jitter: 0.02
  speed_jitter: 0.2
- radius: 0.012
  start: [0.8, -0.35, 0.8]
  end: [0.8, 0.05, 0.52]
  speed: 0.07
  motion: pingpong
  start_jitter: 0.02
  speed_jitter: 0.2
