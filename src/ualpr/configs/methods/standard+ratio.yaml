description: >
  Standard network, cosine ranking; training-free U = ratio of the retrieval (docs/localization.md).
method: standard+ratio
options:
  k: 10                 # top-K (spread, zscore)
  place_radius_m: null  # margin / ratio: null = the protocol's (25 m cross-run, 10 m in-session)
  batch_size: 16
