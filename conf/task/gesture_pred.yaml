# @package _global_
# Gesture prediction (docs/design.md): the next second of gestures at 10 Hz, fed ground-truth current gestures as
# in the paper (the cascade feeds the recogniser's estimates). The default for new users is the best predictor
# measured on Knot_Tying LOUO, chosen on the training users' validation trials (docs/results.md): MS-TCN over the
# trial so far with the duration head and the hold prior, the 14 DiPietro features, 60 epochs. One switch away:
#   +experiment=window_pred       the paper's one-second-window Transformer (N=4, h_enc=1, h_dec=4, 40 epochs)
#   +experiment=paper_pred_psm    the same with every setting of the paper's row, as a LOUO multirun
defaults:
  - override /model: mstcn
ensemble: 1                  # K > 1 (whole-trial models): K models averaged; one: an ensemble of 3 tied with one
                             # on the validation trials (docs/results.md)
task:
  name: gesture_pred
  metric: test/acc
  monitor: val/acc
  monitor_mode: max
  direction: maximize
  d_enc: ${input_width:${data.arm},${data.features},${data.pool},${data.task_input}}
                             # encoder width (38 features of one arm group, + the task indicator), for grids
  d_dec: 16
  options:
    hold_prior: true         # true: start from "the current gesture goes on": a learned bonus on its logit
                             # (classifier) or a learned offset against the chance it ends (duration head)
    head: auto               # whole-trial models: duration (per step the chance the current gesture has ended, and
                             # which gesture comes next) | classifier (each future step's gesture); auto: duration
                             # for whole-trial models, classifier for window models (which have only that)
    switch_margin: 0.8       # whole-trial models: predict a change only where its probability beats the current
                             # gesture's by this much (0: argmax; 1 would hold always). A test-time option
                             # (surgformer.evaluate switch_margin=...); 0.95 was the best on the validation trials
                             # of Knot_Tying LOUO at change_temperature 1, 0.8 at 1.5 (docs/results.md)
    change_temperature: 1.5  # duration head, test time: the chance of a change by each step, its logit divided by
                             # this (1: as trained; > 1 softens it). 1.5 with switch_margin 0.8 was chosen on
                             # Knot_Tying LOUO's validation trials (ECE -0.026, 8 of 8 folds; accuracy a tie)
    next_weight: 1.0         # duration head: also learn at every frame which gesture comes next in the training
                             # trial, however far off, with this weight (0: only from changes inside the horizon,
                             # the default before 2026-12-16); 1 was chosen on Knot_Tying LOUO's validation trials
                             # (next gesture +13.3 points, all-steps accuracy a tie; docs/results.md)
    remaining_weight: 0.0    # duration head: one more output, the seconds until the current gesture ends (capped at
                             # 10 s), learnt at every frame by its absolute error with this weight; the time to
                             # change is then read from it (0: from the survival curve, beyond the horizon the
                             # training users' mean)
    pace_prior_s: 16.0       # time to change past the horizon (duration head) and the pace baseline: the training
                             # users' durations stretched by the surgeon's pace so far in the trial (seconds its
                             # finished gestures took against the training users' means, with this many seconds of
                             # prior at pace 1; inf: no stretch); a test-time option too (surgformer.evaluate
                             # pace_prior_s=...), 16 chosen on Knot_Tying LOUO's validation trials
    grammar_weight: 3.0      # the next gesture (however far off) from the model's next-gesture chances times the
                             # training users' transition frequencies to this power (0: the model's alone); a
                             # test-time option too, 3 chosen on Knot_Tying LOUO's validation trials
data:
  hz: 10
  features: dipietro
trainer:
  max_epochs: 60
