# A small PointNetVLAD for the smoke worlds on CPU (minutes): narrow trunk, no T-Nets.
seed: 0
device: auto
data:
  training_set: smoke
model:
  name: pointnetvlad
  kwargs: {feature_size: 64, clusters: 16, output_dim: 64, input_transform: false,
           feature_transform: false}
train:
  epochs: 4
  batch_size: 16
  batch_size_limit: 64
  lr: 1.0e-3
  weight_decay: 1.0e-4
  milestones: [3]
augmentation:
  enabled: true
