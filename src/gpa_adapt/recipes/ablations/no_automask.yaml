# Ablation (paper Table IV): w/o auto-mask.
defaults: [kitti]
loss:
  terms: {automask: {enabled: false}}
