# The Arm scene behind the joint-space shield: the env in action_space="joint_velocity", the
# shield's own joint rates with its joint-limit, singularity and arm-sphere collision barriers
# (PrCBCSafetyWrapper(space="joint") defaults). Every key is an agents.evaluation.EvalConfig
# field; command-line flags override them, e.g. (docs/RESULTS.md, "A scene that puts a sphere on the arm"):
#   python evaluate.py --config configs/eval/arm_joint.yaml --controller ibvs --out runs/arm/ibvs_joint
name: ""
episodes: 50
seed: 100
controller: mpc
shield: prcbc_robust
env_id: OcclusionIBVS-Arm-v0
space: joint
workers: 1
