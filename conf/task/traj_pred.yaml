# @package _global_
# Trajectory prediction (docs/design.md): [K, onehot G] over t+1..t+T_obs and [P current, onehot G future] ->
# P[t+T_obs+1..t+T_obs+T_pred] at 10 Hz, L2 loss summed over T_pred; errors in mm at the last step.
# The decoder is fed ground-truth future gestures, as in the paper. Paper: PSM, N=1, h_enc=6, h_dec=11, 50 epochs.
task:
  name: traj_pred
  metric: test/fde           # Euclidean error of both tooltips at the last step (mm); the paper's per-axis and d
                             # metrics (test/mae_d, ...) and ADE are in metrics.json too
  monitor: val/fde
  monitor_mode: min
  direction: minimize
  d_enc: ${sum:${feature_width:${data.arm},${data.features}},16}   # 38 kinematic features + 16 one-hot gestures
  d_dec: 22                  # 6 positions + 16 one-hot gestures
  options:
    residual: false          # true: predict the displacement from the last observed position (not in the paper)
    relative: false          # true: every position input relative to the last observed one (window models) or as
                             # per-frame displacements (whole-trial models): where a surgeon works does not matter
    damped: false            # true: predict the correction to a damped constant-velocity guess (damping fitted
                             # on the training users)
data:
  hz: 10
  arm: psm
model:
  N: 1
  h_enc: 6
  h_dec: 11
trainer:
  max_epochs: 50
