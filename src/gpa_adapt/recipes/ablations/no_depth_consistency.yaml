# Ablation (paper Table IV): w/o depth consistency: the geo term (lambda_geo) is off; geometric weighting stays.
defaults: [kitti]
loss:
  terms: {geo: {weight: 0.0}}
