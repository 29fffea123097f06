# The default main job: four generated environments, MinkLoc3D trained on the old town, every
# method tested on every environment (cross-run) and on two in-session loops. Meant to finish in
# under 30 minutes on a 2-core laptop CPU; the measured time is in the README.
name: demo
description: >
  Procedural worlds (old town, suburb, campus, riverside). MinkLoc3D trained on the old town;
  the other environments are novel.
seed: 0
device: auto
data:
  worlds: ../worlds/demo.yaml
network: ../train/minkloc3d_demo.yaml
train_on: [oldtown]
test_on: [oldtown, suburb, campus, riverside, oldtown_02, riverside_02]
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
ablation:
  ensemble_sizes: [1, 2, 3, 4, 5]
runtime: {database: 1000, queries: 10, rounds: 3}
