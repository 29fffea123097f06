# The paper's benchmark on the real datasets (GPU machine recommended: five MinkLoc3D trainings of
# 40 epochs per training environment, as in the paper).
#
# Put every dataset's pickles in ONE benchmark folder (data.root) with the standard names, the
# submaps under it as the pickles' relative paths expect:
#   oxford_evaluation_{database,query}.pickle, training_queries_baseline.pickle   (PointNetVLAD)
#   university_/residential_/business_evaluation_{database,query}.pickle             (NUS Inhouse)
#   DCC_03_evaluation_database.pickle, Riverside_02_evaluation_database.pickle       (MulRan)
#   training_queries_DCC.pickle, training_queries_Riverside.pickle                   (MulRan 1+2 / 1+3)
# (`ualpr prepare --format mulran ...` makes the MulRan ones from raw scans.) Then set data.root below.
name: paper
description: >
  Mason et al. (IROS 2023): train on Oxford, DCC or Riverside, test on all; M = 5.
seed: 0
device: auto
data:
  root: /path/to/benchmark_datasets       # EDIT: your dataset root
network: ../train/minkloc3d.yaml
train_on: [baseline, DCC, Riverside]
test_on: [oxford, university, residential, business, DCC_03, Riverside_02]
environments:
  baseline: oxford
  oxford: oxford
  university: nus
  residential: nus
  business: nus
  DCC: dcc
  DCC_03: dcc
  Riverside: riverside
  Riverside_02: riverside
methods:
  standard: {}
  ppe: {config: ../methods/ppe.yaml}
  stun: {config: ../methods/stun.yaml}
  dropout: {config: ../methods/dropout.yaml}
  ensemble: {config: ../methods/ensemble.yaml}
ablation:
  ensemble_sizes: [1, 2, 3, 4, 5]
runtime: {database: 1000, queries: 50, rounds: 3}
architectures:              # the paper's Figure 4 (trained on Oxford)
  train_on: [baseline]
  networks:
    pointnetvlad: ../train/pointnetvlad.yaml
    transloc3d: ../train/transloc3d.yaml
