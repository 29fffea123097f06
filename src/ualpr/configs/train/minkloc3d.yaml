# MinkLoc3D as in the paper / released code (Oxford baseline): batch 16 -> 256 by x1.4 expansion
# whenever fewer than 70 % of triplets are non-zero, Adam lr 1e-3, wd 1e-3, 40 epochs, lr x0.1 at 30.
seed: 0
device: auto
data:
  training_set: baseline          # DIR/training_queries_baseline.pickle
  cache: false                    # real training sets are large; read submaps from disk
  num_workers: 4
model:
  name: minkloc3d
  kwargs: {}                      # quantization_step 0.01, planes 32/64/64, 256-d (defaults)
train:
  epochs: 40
  batch_size: 16
  batch_size_limit: 256
  batch_expansion_rate: 1.4
  batch_expansion_threshold: 0.7
  lr: 1.0e-3
  weight_decay: 1.0e-3
  milestones: [30]
  gamma: 0.1
loss:
  name: batch_hard_triplet
  margin: 0.2
  swap: true
augmentation:
  enabled: true
keep_checkpoints: 3
