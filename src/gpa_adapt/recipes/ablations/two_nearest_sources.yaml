# Ablation (paper Table IV): Keyframe: only the 2 temporally nearest sources per target.
defaults: [kitti]
loss:
  sampling: {max_sources: 2}
