# OcclusionIBVS-Block-v0: the scene's overrides of the defaults (configs/env/default.yaml),
# restated from occlusion_ibvs_env.scenes.BlockScene.scene_overrides (a test keeps them equal).
# gym.make('OcclusionIBVS-Block-v0') applies them; so does EnvConfig.from_yaml on this file.
obstacle_radius: 0.015
obstacle_start: [0.68, -0.18, 0.667]
obstacle_end: [0.68, -0.18, 0.667]
obstacle_speed: 0.0
obstacle_motion: static
obstacle_start_jitter: 0.003
obstacle_speed_jitter: 0.0
max_steps: 500
