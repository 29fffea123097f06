# A network trained only on generated worlds, as good as they can make it for somewhere else:
# six training worlds of every style, six lidars, both frames and full-yaw rotation
# (domain randomisation), tested on the demo's seven sets, all novel to it. Compare with the
# demo's single-world network (docs/benchmark.md, "Real lidar"). Methods that need one trained
# network only, and Scan Context; about 25 minutes on 2 cores.
name: generalist
description: >
  MinkLoc3D trained on six generated worlds with six lidars and full-yaw rotation, tested on
  the demo's test sets (every one novel to it).
seed: 0
device: auto
data:
  worlds: ../worlds/generalist.yaml
network: ../train/minkloc3d_generalist.yaml
train_on: [generalist]
test_on: [oldtown, suburb, campus, riverside, oldtown_02, riverside_02, oldtown_avia]
methods:
  standard: {}
  standard+margin: {}
  standard+ratio: {}
  standard+zscore: {}
  standard+spread: {}
  scancontext: {}
runtime: {enabled: false}
