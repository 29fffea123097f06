# A small TransLoc3D for the smoke worlds on CPU (minutes): coarser quantisation, narrow stem,
# 64 channels, one external-attention layer, 16 NetVLAD clusters, 64-d descriptors.
seed: 0
device: auto
data:
  training_set: smoke
model:
  name: transloc3d
  kwargs: {quantization_step: 0.02, planes: [16, 32], channels: 64, layers: 1, heads: 4,
           memory_units: 32, clusters: 16, output_dim: 64}
train:
  epochs: 4
  batch_size: 16
  batch_size_limit: 64
  lr: 1.0e-3
  weight_decay: 1.0e-4
  milestones: [3]
augmentation:
  enabled: true
keep_checkpoints: 2
