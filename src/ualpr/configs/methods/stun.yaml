description: >
  STUN: student = network + sigmoid(Linear) variance head, initialised from a frozen teacher;
  cosine ranking; U = mean query variance. Paper settings.
method: stun
options:
  batch_size: 16
train:
  lr: 1.0e-5
  epochs: 60
  batch_size: 32
