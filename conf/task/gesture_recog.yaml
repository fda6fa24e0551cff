# @package _global_
# Gesture recognition (docs/design.md). The default for new users is the best online recogniser measured on
# Knot_Tying LOUO, chosen on the training users' validation trials (docs/results.md): MS-TCN over the trial so
# far, 5 Hz, the 14 DiPietro features, rotation/scaling/time-warp augmentation, 100 epochs. One switch away:
#   model.causal=false                    the offline form (the whole trial)
#   +experiment=paper_recog_psm (or _mtm) the paper's window Transformer, its settings and decoding
#   +experiment=window_recog              the best one-second-window recogniser (the parallel decoder)
defaults:
  - override /model: mstcn
ensemble: 1                  # K > 1 (whole-trial models): K models averaged; one: an ensemble of 3 tied with one
                             # on the validation trials (docs/results.md)
task:
  name: gesture_recog
  metric: test/acc           # the paper's window accuracy (window models: end to end; acc_teacher_forced beside it)
  monitor: val/acc
  monitor_mode: max
  direction: maximize
  d_enc: ${input_width:${data.arm},${data.features},${data.pool},${data.task_input}}
                             # encoder width (38 features of one arm group, + the task indicator), for grids
  d_dec: 16
  options:
    decoder: parallel        # window Transformer: parallel (no label input, one pass, no exposure bias; the best
                             # window recogniser on Knot_Tying LOUO, docs/knot_tying_louo.md) | autoregressive (paper)
    # the three below act only with decoder=autoregressive (where labels are fed back)
    start: zeros             # first decoder input at test: zeros (with beam 4 the best autoregressive decoding on
                             # Knot_Tying LOUO, and online labels stop flickering) | random (the paper's R, drawn
                             # anew for every window) | learned
    scheduled_sampling: 0.0  # max chance a training decoder input is the model's own label (0: teacher forcing)
    beam: 4                  # test-time beam width (4: best autoregressive decoding on Knot_Tying LOUO; 1: greedy)
    smoothing: 0.15          # whole-trial models: weight of MS-TCN's truncated smoothing loss (0: cross-entropy only)
    filter: none             # whole-trial models: none | hmm (the training users' gesture transitions as an HMM over
                             # the frame posteriors: online forward filtering, offline the Viterbi path)
    filter_weight: 0.5       # weight of the transitions in filter=hmm (0: no memory, only unseen gestures removed)
data:
  hz: 5
  features: dipietro
  augment:                   # a new surgeon's style (training only): val/acc 0.790 against 0.773 without
    rotate_deg: 15.0
    scale: 0.1
    time_warp: 0.1
trainer:
  max_epochs: 100
