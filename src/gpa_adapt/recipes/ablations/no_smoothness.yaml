# Ablation (paper Table IV): w/o smoothness regularisation.
defaults: [kitti]
loss:
  terms: {smooth: {weight: 0.0}}
