# OcclusionIBVS-Arm-v0: the scene's overrides of the defaults (configs/env/default.yaml),
# restated from occlusion_ibvs_env.scenes.ArmScene.scene_overrides (a test keeps them equal).
# gym.make('OcclusionIBVS-Arm-v0') applies them; so does EnvConfig.from_yaml on this file.
obstacle_radius: 0.03
obstacle_start: [0.34, 0.45, 0.92]
obstacle_end: [0.34, -0.15, 0.92]
obstacle_speed: 0.2
obstacle_motion: constant
obstacle_start_jitter: 0.01
obstacle_speed_jitter: 0.2
