# @package _global_
# Gesture recognition (docs/design.md): K[t+1..t+T_obs] -> G[t+1..t+T_obs] at 30 Hz; teacher forcing in training,
# autoregressive decoding from a start vector at test (the paper; default here: the parallel decoder).
# Paper: N=1, h_enc=1, h_dec=1, 15 epochs.
task:
  name: gesture_recog
  metric: test/acc           # end-to-end accuracy (autoregressive: test/acc_teacher_forced is logged beside it)
  monitor: val/acc
  monitor_mode: max
  direction: maximize
  d_enc: ${feature_width:${data.arm},${data.features}}   # encoder width (38 features of one arm group), for grids
  d_dec: 16
  options:
    decoder: parallel        # parallel (default: no label input, one pass, no exposure bias; the best end-to-end
                             # recogniser on Knot_Tying LOUO, docs/knot_tying_louo.md) | autoregressive (the paper)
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
  hz: 30
model:
  N: 1
  h_enc: 1
  h_dec: 1
trainer:
  max_epochs: 15
