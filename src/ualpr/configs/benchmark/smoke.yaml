# CI's benchmark: every stage on the smoke worlds, small networks, a few epochs (minutes on 2 cores).
name: smoke
description: Pipeline check on the smoke worlds; the numbers mean little.
seed: 0
device: auto
data:
  worlds: ../worlds/smoke.yaml
network: ../train/minkloc3d_smoke.yaml
train_on: [smoke_town]
test_on: [smoke_town, smoke_river, smoke_town_01]
methods:
  standard: {}
  ppe: {train: {epochs: 3}}
  stun: {train: {epochs: 2, init: scratch, normalized_head: true, lr: 1.0e-3}}
  dropout: {options: {passes: 3}}
  ensemble: {train: {members: 3}}
  distilled: {train: {heads: 3, epochs: 2}}   # beyond the paper: the ensemble in one network
  standard+spread: {}                          # beyond the paper: training-free scores
  standard+margin: {}
  standard+ratio: {}
  standard+zscore: {}
  standard+learned: {train: {buffer_m: 25}}    # a learned error model (a 25 m fold buffer:
                                               # the smoke world is too small for 50 m)
  scancontext: {}                              # the handcrafted baseline: nothing to train
ablation:
  ensemble_sizes: [1, 2, 3]
verify:                                        # <method>+verify rows: candidates registered
  methods: [standard, scancontext]
deploy:                                        # one more network, beside the rows (the smoke
  network: ../train/minkloc3d_smoke.yaml       # world has no sensor-frame training drive)
  train_on: smoke_river
runtime: {database: 200, queries: 3, rounds: 1}
architectures:              # the paper's Figure 4: Standard vs Ensembles for the other networks
  networks:
    pointnetvlad: ../train/pointnetvlad_smoke.yaml
    transloc3d: ../train/transloc3d_smoke.yaml
