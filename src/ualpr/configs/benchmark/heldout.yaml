# The learned error model measured where nothing was tuned (docs/methods.md, "Held out"): the
# demo's worlds and network with only Standard, Deep Ensembles and standard+learned, so that
# other seeds and another training world cost a third of the demo. The demo (seed 0, trained
# on the old town) informed the learned model's features; these runs did not:
#   ualpr benchmark --config heldout --set seed=1 --out runs/heldout_seed1
#   ualpr benchmark --config heldout --set seed=2 --out runs/heldout_seed2
#   ualpr benchmark --config heldout --set 'train_on=[suburb]' --out runs/heldout_suburb
name: heldout
description: >
  Standard, Deep Ensembles and standard+learned of the demo (MinkLoc3D on generated worlds),
  for measuring the learned error model on seeds and a training world it was not tuned on.
seed: 0
device: auto
data:
  worlds: ../worlds/demo.yaml
network: ../train/minkloc3d_demo.yaml
train_on: [oldtown]
test_on: [oldtown, suburb, campus, riverside, oldtown_02, riverside_02, oldtown_avia]
methods:
  standard: {}
  ensemble: {}
  standard+learned: {}
runtime: {enabled: false}
