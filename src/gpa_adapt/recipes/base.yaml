# Paper defaults (GPA-VGGT, "w/o Heads"): keep the pretrained aggregator, draw fresh camera and
# depth heads, train frame + global attention blocks and both heads self-supervised.
# Every other recipe inherits from this one (`defaults: [base]`).
seed: 0
backbone:
  # A VGGT checkpoint: set GPA_VGGT_CHECKPOINT or override backbone.source=/path/model.safetensors.
  source: ${oc.env:GPA_VGGT_CHECKPOINT,checkpoints/vggt-1b.safetensors}
  init: heads            # full | heads | attention | dino  (Table II rows)
heads:
  mode: gpa
  min_depth: 0.1
  max_depth: 100.0
  focal_range: 0.25
  principal_range: 0.05
  init_fov_deg: 60.0
freeze:
  train: [aggregator.frame_blocks.*, aggregator.global_blocks.*, camera_head, depth_head]
  freeze: []
optim:
  lr: 1.0e-4
  weight_decay: 0.01
  warmup_steps: 50
  min_lr_ratio: 0.01
  groups:
    # pretrained attention blocks move at a tenth of the fresh heads' rate (vggt issue #307)
    - params: [aggregator.*]
      lr_scale: 0.1
  activation_checkpointing: true
loss: {}                 # empty = the paper's full objective (gpa-adapt list-terms)
eval:
  window: 10
  overlap: 1
  align: sim3
trainer:
  max_steps: 1000
  # auto: bf16-mixed on a GPU with bf16 (16-mixed on older ones) and on a CPU whose bf16 is native and
  # measured faster, 32-true elsewhere (gpa_adapt.precision); the run prints what it chose
  precision: auto
  gradient_clip_val: 1.0
  log_every_n_steps: 10
  accumulate_grad_batches: 1
