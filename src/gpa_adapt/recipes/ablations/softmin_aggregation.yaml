# Ablation (paper Table IV): Softmin source aggregation with temperature 0.02.
defaults: [kitti]
loss:
  aggregation: {mode: softmin, tau: 0.02}
