# @package _global_
# The one-second-window trajectory predictor: the paper's Transformer (PSM, N=1, h_enc=6, h_dec=11, 50 epochs,
# 10 Hz, absolute positions), its decoder fed ground-truth future gestures. Above the trivial baselines on
# Knot_Tying LOUO only with task.options.relative=true damped=true, and then still below damped constant velocity
# (docs/results.md); the task's default is the whole-trial MS-TCN.
#   python train.py +experiment=window_traj [data=jigsaws data.root=... data.task=...]
defaults:
  - override /task: traj_pred
  - override /model: transformer_traj
ensemble: 1                  # a window model is one network
data:
  arm: psm
  hz: 10
  features: group
trainer:
  max_epochs: 50
task:
  options:
    residual: false
    relative: false
    damped: false
