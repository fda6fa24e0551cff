# @package _global_
# Gesture recognition: the current gesture of every frame. Default: MS-TCN over the trial so far (online), 5 Hz,
# the 14 DiPietro features, augmentation, 100 epochs; why: docs/results.md#recognition. One switch away:
#   model.causal=false                    the offline form (the whole trial)
#   +experiment=paper_recog_psm (or _mtm) the paper's window Transformer, its settings and decoding
#   +experiment=window_recog              the one-second-window Transformer with the parallel decoder
# The task's options (task.options.*: type, range, meaning) are RecognitionOptions in surgformer/tasks/recognition.py.
defaults:
  - _self_
  - /options@task.options: gesture_recog
  - override /model: mstcn
ensemble: 1                  # K > 1 (whole-trial models): K models trained side by side, their posteriors averaged
task:
  name: gesture_recog
  metric: test/acc           # the paper's window accuracy (window models: end to end; acc_teacher_forced beside it)
  monitor: val/acc
  monitor_mode: max
  direction: maximize
  d_enc: ${input_width:${data}}
                             # encoder width (the features read, + the task indicator), for head-count grids
  d_dec: 16
data:
  hz: 5
  features: dipietro
  augment:                   # a new surgeon's style, training only: rotation about the camera axis (degrees),
    rotate_deg: 15.0         # scaling of positions and velocities, time warp (fractions)
    scale: 0.1
    time_warp: 0.1
trainer:
  max_epochs: 100
