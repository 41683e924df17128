# The main-job demo: the packaged tiny VGGT (pre-trained *supervised* on clear synthetic streets by
# scripts/make_demo_checkpoint.py) adapted self-supervised to snowy streets it has never seen, on CPU.
#
# "before" = the pretrained network read with its own heads (VGGT reading, the paper's "VGGT without
# retraining"); "after" = the GPA-adapted model. Both are evaluated on the unlabeled target sequence
# they are adapted on (target-sequence adaptation: ground truth is read only for the ATE/RPE report).
#
# Initialisation: the paper's best row re-draws the heads ("w/o Heads"); at this toy scale and a few
# hundred CPU steps fresh heads do not converge, so the demo uses the "VGGT + Full" row of Table II
# (keep every pretrained weight, read the heads as GPA branches). `backbone.init=heads` runs the
# paper's setting (give it trainer.max_steps=3000 or more).
defaults: [base]
backbone:
  source: demo
  init: full
heads:
  min_depth: 0.5
  max_depth: 80.0
optim:
  lr: 1.0e-4
  warmup_steps: 20
  min_lr_ratio: 0.05
  activation_checkpointing: false
data:
  train:
    - synth:snow?frames=60&seed=7&size=56x168&stops=0
  size: 6
  resize: [56, 168]
  batch_size: 1
  windows_per_epoch: 50
  augment: false
eval:
  sequences:
    - synth:snow?frames=60&seed=7&size=56x168&stops=0
  window: 6
  overlap: 2
  resize: [56, 168]
trainer:
  max_steps: 600
  precision: 32-true
  accelerator: cpu
  devices: 1
  log_every_n_steps: 10
  enable_model_summary: false
  num_sanity_val_steps: 0
