# PointNetVLAD as in the released comparison: batch 16 (no expansion), lr 1e-4, 80 epochs.
seed: 0
device: auto
data:
  training_set: baseline
  cache: false
  num_workers: 4
model:
  name: pointnetvlad
  kwargs: {}                      # 1024-d PointNet features, 64 clusters, 256-d, both T-Nets
train:
  epochs: 80
  batch_size: 16
  batch_size_limit: null
  lr: 1.0e-4
  weight_decay: 1.0e-3
  milestones: []
loss:
  name: batch_hard_triplet
  margin: 0.2
  swap: true
augmentation:
  enabled: true
keep_checkpoints: 3
