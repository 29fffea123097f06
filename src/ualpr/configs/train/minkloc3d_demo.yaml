# MinkLoc3D for the demo worlds on a 2-core CPU (target: a few minutes): paper-shaped network at
# a coarser quantisation, a short schedule, batch expansion kept (16 -> 64).
seed: 0
device: auto
data:
  training_set: oldtown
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
keep_checkpoints: 2
