# Real lidar: the generalist network (configs/benchmark/generalist.yaml) and Scan Context on two
# real handheld Livox Avia recordings of one place, beside the generated test sets, in one
# report. The recordings are not shipped: prepare them, then point --extra-data at the folder
# (docs/benchmark.md, "Real lidar"):
#   ualpr prepare --format kitti --input hku_pair/HKU_1 --out real/hku --name HKU_1 --exclude-seconds 30
#   ualpr prepare --format kitti --input hku_pair/HKU_2 --out real/hku --name HKU_2 --exclude-seconds 30
#   ualpr prepare --format kitti --input hku_pair/HKU_1 hku_pair/HKU_2 --protocol cross-run \
#       --transform - hku_pair/T_HKU1world_from_HKU2world.txt --positive-m 5 \
#       --spacing-m 0 --out real/hku --name HKU_cross
#   ualpr benchmark --config hku --extra-data real/hku --out runs/hku
# They are two minutes long: the in-session exclusion window is 30 s, not the paper's 90 s;
# HKU_cross matches each recording against the other (positives within 5 m: the area is
# 15 x 15 m).
name: hku
description: >
  The generalist MinkLoc3D and Scan Context on two real Livox Avia recordings (in-session,
  30 s / 10 m, and one against the other, 5 m) and on the demo's generated test sets.
seed: 0
device: auto
data:
  worlds: ../worlds/generalist.yaml
network: ../train/minkloc3d_generalist.yaml
train_on: [generalist]
test_on: [oldtown, suburb, campus, riverside, oldtown_02, riverside_02, oldtown_avia, HKU_1,
          HKU_2, HKU_cross]
protocols:
  HKU_1: {exclude_seconds: 30}
  HKU_2: {exclude_seconds: 30}
methods:
  standard: {}
  standard+margin: {}
  standard+ratio: {}
  standard+zscore: {}
  standard+spread: {}
  scancontext: {}
runtime: {enabled: false}
