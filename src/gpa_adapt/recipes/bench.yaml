# The adaptation recipe the benchmark suite (benchmarks/adaptation.py) and the demo share: the
# packaged tiny VGGT (pre-trained *supervised* on clear synthetic streets by
# scripts/make_demo_checkpoint.py) adapted self-supervised on the unlabeled target sequence, on CPU.
# The suite swaps in each target with data.train=[...] eval.sequences=[...]; demo.yaml names one.
#
# Initialisation: "VGGT + Full" of Table II (keep every pretrained weight, read the heads as GPA
# branches). The paper's "w/o Heads" row is `backbone.init=heads`, which uses the fresh-head
# warm-up below (optim.fresh_*: only the re-drawn heads learn at first, at a higher rate).
#
# Step budget: a short, gentle adaptation (150 steps at lr 5e-5; global-attention blocks at a tenth
# of that through base's lr_scale, frame blocks frozen).
defaults: [base]
backbone:
  source: demo
  init: full
freeze:
  train: [aggregator.global_blocks.*, camera_head, depth_head]
heads:
  min_depth: 0.5
  max_depth: 80.0
optim:
  lr: 5.0e-5
  warmup_steps: 20
  min_lr_ratio: 0.05
  fresh_lr_scale: 10.0
  fresh_warmup_steps: 50
  activation_checkpointing: false
data:
  window: 6
  resize: [56, 168]
  batch_size: 1
  windows_per_epoch: 50
  augment: false
eval:
  window: 6
  overlap: 2
  resize: [56, 168]
trainer:
  max_steps: 150
  precision: 32-true
  accelerator: cpu
  devices: 1
  log_every_n_steps: 10
  enable_model_summary: false
  num_sanity_val_steps: 0
