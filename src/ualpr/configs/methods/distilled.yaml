description: >
  Distilled ensemble: one network (member 0, fine-tuned) with 5 residual heads, head m trained
  to point where ensemble member m points (cosine loss); matched as the ensemble (mean cosine
  over heads), at one network's cost.
method: distilled
options:
  uncertainty: similarity   # or: variance (of the top-1 similarity over heads)
  batch_size: 16
train:
  heads: 5                  # at most the teacher ensemble's members
  epochs: 8
  batch_size: 16
  lr: 1.0e-3                # heads
  backbone_lr: 1.0e-4       # the network (0: frozen)
  hidden: 256
