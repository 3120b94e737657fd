# Default evaluation: the MPC expert behind the PrCBC shield, 50 seeded episodes of the
# default (randomised) scene under the default pixel noise (variance 10 px^2).
# Every key is an agents.evaluation.EvalConfig field; command-line flags override them.
name: ""  # empty: runs are labelled <controller>+<shield>
episodes: 50
seed: 0
controller: mpc
controller_params: {}
shield: prcbc
shield_params:
  confidence: 0.9
env_id: OcclusionIBVS-v0  # a registered scene, one of occlusion_ibvs_env.SCENE_IDS
env_config: configs/env/default.yaml
env_overrides: {}
workers: 0
hold_steps: 50  # held success: the goal holds at each of the last 50 steps (agents.evaluation)
