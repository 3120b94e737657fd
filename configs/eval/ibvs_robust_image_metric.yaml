# IBVS behind prcbc_robust (wrapper defaults) with the shield's image metric
# (safety.metric: the change of the twist is weighted by the change of the features' image
# velocity, so the shield dodges the sphere by parallax instead of pushing the pattern).
# docs/RESULTS.md, "The shield's metric": compare with the same run at metric: twist.
# The image metric is the library default since 2026-12-22, so this config equals the
# default shield; it is kept for the commands of docs/RESULTS.md that name it.
# Run on another scene with --env-id, other seeds with --seed.
name: ibvs+prcbc_robust+image_metric
episodes: 50
seed: 0
controller: ibvs
controller_params: {}
shield: prcbc_robust
shield_params: {metric: image}
env_id: OcclusionIBVS-v0
workers: 2
