# Ablation (paper Table IV): w/o geometric weighting: photo is not multiplied by (1 - geo).
defaults: [kitti]
loss:
  terms: {photo: {geometric_weighting: false}}
