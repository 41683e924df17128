# The main-job demo: the benchmark recipe (bench.yaml) adapting the packaged tiny VGGT to a snowy
# street it has never seen, with a 90-degree junction turn and speed changes (so that a straight
# line at constant speed is not a good answer), on CPU in a few minutes.
#
# "before" = the pretrained network read with its own heads (VGGT reading); "before_gpa" = the same
# network read through the GPA heads; "after" = the GPA-adapted model; "baselines" = constant
# velocity and OpenCV VO. All are evaluated on the unlabeled target sequence they are adapted on
# (target-sequence adaptation: ground truth is read only for the ATE/RPE report).
defaults: [bench]
data:
  train:
    - synth:snow?route=junctions&frames=60&seed=7&size=56x168&stops=0
eval:
  sequences:
    - synth:snow?route=junctions&frames=60&seed=7&size=56x168&stops=0
