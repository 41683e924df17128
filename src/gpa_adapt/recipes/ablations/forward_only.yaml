# Ablation (paper Table IV): Forward-only supervision (lambda_rev = 0): reverse pairs are dropped.
defaults: [kitti]
loss:
  sampling: {lambda_rev: 0.0}
