# OcclusionIBVS-Pass-v0: the scene's overrides of the defaults (configs/env/default.yaml),
# restated from occlusion_ibvs_env.scenes.PassScene.scene_overrides (a test keeps them equal).
# gym.make('OcclusionIBVS-Pass-v0') applies them; so does EnvConfig.from_yaml on this file.
obstacle_start: [0.95, 0.0, 0.807]
obstacle_end: [0.95, -0.3, 0.507]
obstacle_speed: 0.06
obstacle_motion: constant
obstacle_start_jitter: 0.01
obstacle_speed_jitter: 0.1
max_steps: 750
