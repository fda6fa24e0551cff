# @package _global_
# Gesture prediction (docs/design.md): K and current G over t+1..t+T_obs -> G[t+T_obs+1..t+T_obs+T_pred] at 10 Hz,
# one pass. The decoder is fed ground-truth current gestures, as in the paper. Paper: N=4, h_enc=1, h_dec=4, 40 epochs.
task:
  name: gesture_pred
  metric: test/acc
  monitor: val/acc
  monitor_mode: max
  direction: maximize
  d_enc: ${feature_width:${data.arm},${data.features}}   # encoder width (38 features of one arm group), for grids
  d_dec: 16
  options:
    hold_prior: false        # true: start from "the current gesture goes on": a learned bonus on its logit
                             # (classifier) or a learned offset against the chance it ends (duration head)
    head: classifier         # whole-trial models: classifier (each future step's gesture) | duration (per step the
                             # chance the current gesture has ended, and which gesture comes next)
    switch_margin: 0.0       # whole-trial models: predict a change only where its probability beats the current
                             # gesture's by this much (a test-time option: surgformer.evaluate switch_margin=...)
data:
  hz: 10
model:
  N: 4
  h_enc: 1
  h_dec: 4
trainer:
  max_epochs: 40
