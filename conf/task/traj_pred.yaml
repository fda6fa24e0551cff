# @package _global_
# Trajectory prediction (docs/design.md): [K, onehot G] over t+1..t+T_obs and [P current, onehot G future] ->
# P[t+T_obs+1..t+T_obs+T_pred] at 10 Hz, L2 loss summed over T_pred; errors in mm. Fed ground-truth future
# gestures, as in the paper. The default for new users is the best predictor measured on Knot_Tying LOUO, chosen on
# the training users' validation trials (docs/results.md): 3 MS-TCNs over the trial so far, per-frame displacements,
# a correction to damped constant velocity, the 38 columns of the arm group, 60 epochs. One switch away:
#   +experiment=window_traj       the paper's one-second-window Transformer (N=1, h_enc=6, h_dec=11, 50 epochs)
#   +experiment=paper_traj_psm    the same with every setting of the paper's row, as a LOUO multirun
defaults:
  - override /model: mstcn
ensemble: 3                  # 3 MS-TCNs averaged (K modes each: one mixture of their 3 x K): chosen on validation,
                             # Knot_Tying LOUO 1 s FDE -0.27 mm against one, 8 of 8 folds (docs/results.md);
                             # ensemble=1 for one model (window models are one network: they need it)
task:
  name: traj_pred
  metric: test/fde           # Euclidean error of both tooltips at the last step (mm); the paper's per-axis and d
                             # metrics (test/mae_d, ...) and ADE are in metrics.json too
  monitor: val/fde
  monitor_mode: min
  direction: minimize
  d_enc: ${sum:${input_width:${data.arm},${data.features},${data.pool},${data.task_input}},16}
                             # 38 kinematic features (+ the task indicator) + 16 one-hot gestures
  d_dec: 22                  # 6 positions + 16 one-hot gestures
  options:
    residual: false          # true: predict the displacement from the last observed position (not in the paper)
    relative: true           # true: every position input relative to the last observed one (window models) or as
                             # per-frame displacements (whole-trial models): where a surgeon works does not matter
    damped: true             # true: predict the correction to a damped constant-velocity guess (damping fitted
                             # on the training users)
    modes: 1                 # K > 1 (whole-trial models): K weighted hypotheses of the path with a spread per step,
                             # trained by their likelihood; adds best-of-K, endpoint NLL and 50/90% coverage
    mode_loss: nll           # K > 1: how the K paths learn: nll (the mixture's likelihood) or wta (the closest path
                             # alone moves toward the truth, best-of-K; weights and spreads still by likelihood)
    hypotheses: cover        # K > 1: which K paths best-of-K scores: K that spread over the mixture (cover: least
                             # expected best-of-K under it) or the K most likely modes (top); cover was chosen on
                             # the validation trials (Knot_Tying LOUO 1 s, 5 modes: minFDE@5 -0.16 mm, 8 of 8
                             # folds; docs/results.md). A test-time option too
    point: mean              # K > 1: the point forecast (FDE, the stream's path) is the mixture's mean (mean) or
                             # the most likely mode (mode); mean was chosen on the validation trials (Knot_Tying
                             # LOUO 1 s: FDE -0.18 mm, 7 of 8 folds; docs/results.md). A test-time option too
data:
  hz: 10
  arm: psm
trainer:
  max_epochs: 60
