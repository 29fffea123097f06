# The default main job: four generated environments, MinkLoc3D trained on the old town, every
# method tested on every environment (cross-run), on two in-session loops and on an old town
# seen by a lidar the network never trained on (a narrow 70-degree view, like a Livox Avia). Meant to finish in
# under 30 minutes on a 2-core laptop CPU; the measured time is in the README.
name: demo
description: >
  Procedural worlds (old town, suburb, campus, riverside). MinkLoc3D trained on the old town;
  the other environments are novel, and so is oldtown_avia: an old town recorded with a
  narrow-view lidar (70 degrees, like a Livox Avia) instead of the 64-beam spinning one.
seed: 0
device: auto
data:
  worlds: ../worlds/demo.yaml
network: ../train/minkloc3d_demo.yaml
train_on: [oldtown]
test_on: [oldtown, suburb, campus, riverside, oldtown_02, riverside_02, oldtown_avia]
methods:
  standard: {}
  ppe: {}
  stun: {train: {epochs: 10, init: scratch, normalized_head: true, lr: 1.0e-3}}  # docs/methods.md
  dropout: {}
  ensemble: {}
  # beyond the paper: two ensembles at about one network's cost, and training-free scores
  distilled: {}                                                       # 5 heads learn the members
  packed: {train: {members: 4, planes: [48, 96, 96], output_dim: 384}}  # 4 members, 1.5x wide
  standard+spread: {}
  standard+margin: {}
  standard+ratio: {}
  standard+zscore: {}
  standard+learned: {}   # P(top-1 wrong) from retrieval evidence; trained on folds of the old town
  scancontext: {}        # the handcrafted baseline (Kim and Kim, 2018): nothing to train
ablation:
  ensemble_sizes: [1, 2, 3, 4, 5]
verify:                  # rows <method>+verify: candidates registered to the query (issue 28)
  methods: [standard, ensemble, scancontext]
deploy:                  # a sensor-frame, full-yaw network for loop closure on raw scans
  network: ../train/minkloc3d_sensor.yaml
  train_on: oldtown_insession
runtime: {database: 1000, queries: 10, rounds: 3}
