# Standard's ranking; U = P(top-1 wrong) from a logistic regression on the retrieval's evidence
# (docs/methods.md, "Learned error prediction"). Trained on the training world only: spatial
# folds (the base network retrained without each strip) and its in-session drives.
method: standard+learned
options:
  top_k: 10       # the top-K the evidence reads
  density_k: 5    # nearest other places of the top-1 in its density feature
train:
  folds: 2        # spatial folds; each retrains the base network once (0: none)
  buffer_m: 25.0  # training submaps this close to a held-out strip are left out of its fold
  insession: true # also the training world's in-session drives, where the data have them
  c: 0.01         # inverse L2 strength of the logistic regression
  features: [s1, top1_density, s1_over_density, s1_over_nearest, reciprocal_rank, native]
