description: Standard network; U = -(top-1 cosine similarity).
method: standard
options:
  batch_size: 16
