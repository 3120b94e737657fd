# OcclusionIBVS-Fast-v0: the scene's overrides of the defaults (configs/env/default.yaml),
# restated from occlusion_ibvs_env.scenes.FastScene.scene_overrides (a test keeps them equal).
# gym.make('OcclusionIBVS-Fast-v0') applies them; so does EnvConfig.from_yaml on this file.
{obstacle_speed: 0.2, obstacle_speed_jitter: 0.2}
