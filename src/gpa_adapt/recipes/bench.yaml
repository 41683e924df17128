# The adaptation recipe the benchmark suite (benchmarks/adaptation.py) and the demo share: the
# packaged tiny VGGT (pre-trained *supervised* on clear synthetic streets by
# scripts/make_demo_checkpoint.py) adapted self-supervised on the unlabeled target sequence, on CPU.
# The suite swaps in each target with data.train=[...] eval.sequences=[...]; demo.yaml names one.
#
# Initialisation: "VGGT + Full" of Table II (keep every pretrained weight, read the heads as GPA
# branches). The paper's "w/o Heads" row is `backbone.init=heads`: with the current packaged file it
# won one seed (mean ATE 1.309 m against 1.427) but lost over three (1.536 against 1.425, seed spread
# up to 1.1 m; benchmarks/RESULTS.md, Table II). Fresh heads learn at the same rate as the rest
# (optim.fresh_lr_scale 1, no head-only warm-up): a faster fresh camera head makes the per-window
# translation jitter.
#
# Depth: the pretrained depth head is read as it is (heads.depth_reading: auto -> vggt with init
# full), clamped to [0.05, 80] network units: the paper's normalised inverse depth compresses a
# pretrained head's depth and a floor of 0.5 clamps the near road. Chosen on the whole suite with
# the previous packaged file (mean ATE after adaptation 1.482 m with min_depth 0.05, 1.588 with 0.5,
# 1.666 with the monodepth2 reading; lr 2e-4 worse on every target run) and re-checked with the
# current one (seed 0: 1.427 m; lr 1e-4 1.452; 300 steps 1.432).
#
# Step budget: a short, gentle adaptation (150 steps at lr 5e-5; global-attention blocks at a tenth
# of that through base's lr_scale, frame blocks frozen).
#
# Objective: the paper's, without the confidence term (loss.terms.conf.enabled: false; candidate K
# of benchmarks/RESULTS.md). The stand-in's pre-trained confidence (mean C 6-10) is otherwise pulled
# to the GPA optimum in the first steps, and that, not view synthesis, is what the early gradient
# does. With the current packaged file, 3 training seeds on the suite: mean ATE after 1.137 m against
# 1.190 m with the term (lower on 8 of 9 targets), depth AbsRel 0.232 against 0.235; it loses the
# snowy junction targets (the demo's among them). The real-checkpoint recipes keep the full objective.
defaults: [base]
backbone:
  source: demo
  init: full
freeze:
  train: [aggregator.global_blocks.*, camera_head, depth_head]
loss:
  terms:
    conf:
      enabled: false
heads:
  min_depth: 0.05
  max_depth: 80.0
optim:
  lr: 5.0e-5
  warmup_steps: 20
  min_lr_ratio: 0.05
  fresh_lr_scale: 1.0
  fresh_warmup_steps: 0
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
