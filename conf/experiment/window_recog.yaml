# @package _global_
# The best one-second-window recogniser measured on Knot_Tying LOUO before whole-trial models (docs/results.md):
# the paper's Transformer with the parallel decoder (no label input, one pass), 30 Hz, 15 epochs.
#   python train.py +experiment=window_recog [data=jigsaws data.root=... data.task=...]
defaults:
  - override /task: gesture_recog
  - override /model: transformer_recog
data:
  augment: {rotate_deg: 0.0, scale: 0.0, time_warp: 0.0}   # whole-trial models only
  hz: 30
  features: group
trainer:
  max_epochs: 15
task:
  options:
    decoder: parallel
