# The demo network's shape for loop closure on a robot: trained on the old town's in-session
# drives (scans in the sensor frame, as a robot sees them) with a random full turn per sample,
# so that at run time it needs no heading from the poses and a place driven the other way is a
# place seen before (docs/localization.md). The demo trains it beside the benchmark's networks
# (`deploy:` in configs/benchmark/demo.yaml): OUT/runs/oldtown_insession@deploy/standard.
seed: 0
device: auto
data:
  training_set: oldtown_insession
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
