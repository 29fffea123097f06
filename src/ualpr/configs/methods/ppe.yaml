description: >
  PPE: variance head (Linear-BN-ReLU-Linear) on the pooled descriptor of a frozen standard
  network, trained with the mean negative Mutual Likelihood Score; ranking and U by MLS.
method: ppe
options:
  batch_size: 16
  max_elements: 4194304     # MLS block size bound (query x entry x dim values)
train:
  lr: 0.01                  # the released code's
  epochs: 40
  batch_pairs: 64
  hidden: 256
  normalize: true           # mu = L2-normalised descriptor (as in PFE)
