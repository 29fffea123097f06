# TransLoc3D as in the paper's comparison (REFERENCE.md): batch 32 -> 64 by x1.4 expansion
# whenever fewer than 70 % of triplets are non-zero, Adam lr 2e-4, 80 epochs.
seed: 0
device: auto
data:
  training_set: baseline          # DIR/training_queries_baseline.pickle
  cache: false                    # real training sets are large; read submaps from disk
  num_workers: 4
model:
  name: transloc3d
  kwargs: {}                      # quantization_step 0.01, stem 32/64 (stride 4), 256 channels,
                                  # ARF dilations 1/2/3, 2 external-attention layers (4 heads,
                                  # 64 memory units), NetVLAD 64 clusters, 256-d (defaults)
train:
  epochs: 80
  batch_size: 32
  batch_size_limit: 64
  batch_expansion_rate: 1.4
  batch_expansion_threshold: 0.7
  lr: 2.0e-4
  weight_decay: 1.0e-3
  milestones: []
loss:
  name: batch_hard_triplet
  margin: 0.2
  swap: true
augmentation:
  enabled: true
keep_checkpoints: 3
