# Ablation (paper Table IV): Mean source aggregation instead of the per-pixel minimum.
defaults: [kitti]
loss:
  aggregation: {mode: mean}
