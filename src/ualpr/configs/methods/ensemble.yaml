description: >
  Deep Ensembles: 5 standard networks with different seeds (initial weights, data order);
  mean cosine ranking.
method: ensemble
options:
  uncertainty: similarity   # or: variance (of the top-1 similarity over members)
  batch_size: 16
train:
  members: 5
