# The generalist MinkLoc3D: the demo network's shape and schedule on the pooled training set of
# six worlds, six lidars and both frames (`configs/worlds/generalist.yaml`), with a random
# full-yaw rotation per sample so that a place driven the other way is a place seen before.
# About 5,100 training tuples: 18 minutes on 2 cores (AMD EPYC; docs/results/hku.json).
seed: 0
device: auto
data:
  training_set: generalist
model:
  name: minkloc3d
  kwargs: {quantization_step: 0.02, planes: [32, 64, 64], output_dim: 256}
train:
  epochs: 16
  batch_size: 16
  batch_size_limit: 64
  lr: 1.0e-3
  weight_decay: 1.0e-3
  milestones: [12]
augmentation:
  enabled: true
  sample_yaw_deg: 180
keep_checkpoints: 2
