# Ablation (paper Table IV): L1 photometric loss only (w/o SSIM); the auto-mask uses the same error.
defaults: [kitti]
loss:
  terms: {photo: {ssim_weight: 0.0}}
