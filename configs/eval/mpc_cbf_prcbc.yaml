# MPC with the linearised occlusion certificates inside its horizon (MPC-CBF), still behind
# the PrCBC shield: compare with configs/eval/default.yaml ("MPC, then shield") on the same
# 50 seeded episodes for convergence time at equal safety.
name: mpc_cbf+prcbc
episodes: 50
seed: 0
controller: mpc
controller_params: {occlusion_constraints: true, radius_model: cone}
shield: prcbc
shield_params: {confidence: 0.9}
env_config: configs/env/default.yaml
env_overrides: {}
workers: 0
