# Ablation (paper Table IV): Adjacent-pair supervision only: every frame a target, sources t-1 and t+1.
defaults: [kitti]
loss:
  sampling: {mode: adjacent}
