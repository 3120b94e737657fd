# Fast-v0 behind the joint-space prcbc_robust shield without its singularity barrier
# (joint_options.sigma_floor: null), to measure what that barrier costs on Fast
# (docs/RESULTS.md, "What is left on Fast and Multi in joint space"). Every key is an
# agents.evaluation.EvalConfig field; command-line flags override them, e.g.
#   python evaluate.py --config configs/eval/fast_joint_no_singularity.yaml --controller ibvs --out runs/fast_nosing/ibvs
# sigma_floor: null is the default now (the barrier is opt-in); set 0.05 here for the old default.
name: ""
episodes: 200
seed: 0
controller: mpc
shield: prcbc_robust
shield_params:
  joint_options:
    sigma_floor: null
env_id: OcclusionIBVS-Fast-v0
space: joint
workers: 1
