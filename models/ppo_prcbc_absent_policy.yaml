residual: true
residual_scale: 0.5
ibvs_params: {gain: 1.0}
shield: prcbc_robust
shield_params: {confidence: 0.9, penalty: 0.1}
vecnormalize: true
observation_space:
  type: Dict
  spaces:
    desired_features:
      type: Box
      shape: [8]
      dtype: float32
      low: [-2.0, -2.0, -2.0, -2.0, -2.0, -2.0, -2.0, -2.0]
      high: [2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0]
    feature_depths:
      type: Box
      shape: [4]
      dtype: float32
      low: [0.0, 0.0, 0.0, 0.0]
      high: [10.0, 10.0, 10.0, 10.0]
    features:
      type: Box
      shape: [8]
      dtype: float32
      low: [-2.0, -2.0, -2.0, -2.0, -2.0, -2.0, -2.0, -2.0]
      high: [2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0]
    obstacle_center:
      type: Box
      shape: [2]
      dtype: float32
      low: [-10.0, -10.0]
      high: [10.0, 10.0]
    obstacle_depth:
      type: Box
      shape: [1]
      dtype: float32
      low: [-10.0]
      high: [10.0]
    obstacle_radius:
      type: Box
      shape: [1]
      dtype: float32
      low: [0.0]
      high: [10.0]
action_space:
  type: Box
  shape: [6]
  dtype: float32
  low: [-1.0, -1.0, -1.0, -1.0, -1.0, -1.0]
  high: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
twist_scale: [0.25, 0.25, 0.25, 0.6, 0.6, 0.6]
