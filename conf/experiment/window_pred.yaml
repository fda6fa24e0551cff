# @package _global_
# The one-second-window gesture predictor: the paper's Transformer (N=4, h_enc=1, h_dec=4, 40 epochs, the 38
# columns of the arm group, 10 Hz), its decoder fed ground-truth current gestures. Below holding the current
# gesture on Knot_Tying LOUO (docs/results.md); the task's default is the whole-trial MS-TCN.
#   python train.py +experiment=window_pred [data=jigsaws data.root=... data.task=...]
defaults:
  - override /task: gesture_pred
  - override /model: transformer_pred
data:
  hz: 10
  features: group
trainer:
  max_epochs: 40
task:
  options:
    hold_prior: false
    head: classifier
