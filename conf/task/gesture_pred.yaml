# @package _global_
# Gesture prediction: the next second of gestures at 10 Hz, fed the ground-truth current gestures as in the paper
# (the cascade feeds the recogniser's estimates). Default: MS-TCN over the trial so far with the duration head and
# the hold prior, the 14 DiPietro features, 60 epochs; why: docs/results.md#gesture-prediction. One switch away:
#   +experiment=window_pred       the paper's one-second-window Transformer (N=4, h_enc=1, h_dec=4, 40 epochs)
#   +experiment=paper_pred_psm    the same with every setting of the paper's row, as a LOUO multirun
# The task's options (task.options.*: type, range, meaning) are PredictionOptions in surgformer/tasks/prediction.py.
defaults:
  - _self_
  - /options@task.options: gesture_pred
  - override /model: mstcn
ensemble: 1                  # K > 1 (whole-trial models): K models trained side by side, their forecasts averaged
task:
  name: gesture_pred
  metric: test/acc
  monitor: val/acc
  monitor_mode: max
  direction: maximize
  d_enc: ${input_width:${data}}
                             # encoder width (the features read, + the task indicator), for head-count grids
  d_dec: 16
data:
  hz: 10
  features: dipietro
trainer:
  max_epochs: 60
