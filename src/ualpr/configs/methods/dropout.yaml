description: >
  MC Dropout: dropout p=0.5 after the stride-8 lateral 1x1 convolution, trained from scratch;
  5 stochastic passes (only dropout stochastic), mean cosine ranking.
method: dropout
options:
  passes: 5
  uncertainty: similarity   # or: variance (of the top-1 similarity over passes)
  seed: 0
  batch_size: 16
train:
  p: 0.5
