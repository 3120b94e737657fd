residual: true
residual_scale: 0.5
ibvs_params:
  gain: 1.0
shield: prcbc
shield_params:
  confidence: 0.9
  penalty: 0.1
twist_scale:
- 0.25
- 0.25
- 0.25
- 0.6
- 0.6
- 0.6
