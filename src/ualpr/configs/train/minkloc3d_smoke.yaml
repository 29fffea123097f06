# A narrow MinkLoc3D for the smoke worlds (`ualpr generate --config configs/worlds/smoke.yaml`):
# a few CPU epochs to check the pipeline end to end, not to reach paper accuracy.
seed: 0
device: auto
data:
  training_set: smoke_town
model:
  name: minkloc3d
  kwargs: {quantization_step: 0.02, planes: [16, 32, 32], output_dim: 64}
train:
  epochs: 4
  batch_size: 16
  batch_size_limit: 64
  lr: 1.0e-3
  weight_decay: 1.0e-3
  milestones: [3]
augmentation:
  enabled: true
keep_checkpoints: 2
