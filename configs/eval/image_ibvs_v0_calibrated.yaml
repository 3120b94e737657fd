# IBVS on OcclusionIBVS-v0 with image features (320x240 detection image) behind prcbc_robust
# at sigma 0.9, noise_std and invalid margin calibrated from the detector study
# (benchmarks/results/perception/summary_scale0.5.json: conformal 0.262 px = 3.27e-4
# normalized at f = 800 px; invalid margin 8.72 px): the per-episode run of docs/RESULTS.md,
# "Where IBVS on v0 misses, image mode". Every key is an agents.evaluation.EvalConfig field.
#   python evaluate.py --config configs/eval/image_ibvs_v0_calibrated.yaml --out runs/image_ibvs_v0
name: ""
episodes: 50
seed: 0
controller: ibvs
shield: prcbc_robust
shield_params:
  confidence: 0.9
  noise_std: 0.0003272315098211059
  invalid_margin_px: 8.715425111643505
env_id: OcclusionIBVS-v0
env_overrides:
  features_from: image
  image_scale: 0.5
workers: 1
