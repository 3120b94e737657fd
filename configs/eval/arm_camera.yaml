# The Arm scene in camera space: the env in twist mode (its damped least squares maps the twist
# to joint rates), behind the camera-space shield, which has no collision barrier (--shield none:
# no shield). Every key is an agents.evaluation.EvalConfig field; command-line flags override
# them, e.g. (docs/RESULTS.md, "A scene that puts a sphere on the arm"):
#   python evaluate.py --config configs/eval/arm_camera.yaml --controller ibvs --shield none --out runs/arm/ibvs_none
name: ""
episodes: 50
seed: 100
controller: mpc
shield: prcbc_robust
env_id: OcclusionIBVS-Arm-v0
space: camera
workers: 1
