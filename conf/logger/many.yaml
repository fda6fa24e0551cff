# TensorBoard and CSV together.
defaults:
  - tensorboard
  - csv
