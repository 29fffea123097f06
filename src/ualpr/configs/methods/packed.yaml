description: >
  Packed ensemble: 4 independent MinkLoc3D members of 1/4 the width inside one network of
  Standard's size (block-diagonal weights), each trained with its own triplet loss; matched
  as Ensembles (mean member cosine) at one network's cost.
method: packed
options:
  uncertainty: similarity   # or: variance (of the top-1 similarity over members)
  batch_size: 16
train:
  members: 4                # must divide the network's planes and output_dim
