# @package _global_
# Trajectory prediction (SPEC.md): [K, onehot G] over t+1..t+T_obs and [P current, onehot G future] ->
# P[t+T_obs+1..t+T_obs+T_pred] at 10 Hz, L2 loss summed over T_pred; errors in mm at the last step.
# The decoder is fed ground-truth future gestures, as in the paper. Paper: PSM, N=1, h_enc=6, h_dec=11, 50 epochs.
task:
  name: traj_pred
  metric: test/mae_d         # mean of MAE d1 and d2 (mm); every axis of both arms is in metrics.json
  monitor: val/mae_d
  monitor_mode: min
  direction: minimize
  d_enc: 54                  # 38 kinematic features + 16 one-hot gestures
  d_dec: 22                  # 6 positions + 16 one-hot gestures
  options:
    residual: false          # true: predict the displacement from the last observed position (not in the paper)
data:
  hz: 10
  arm: psm
model:
  N: 1
  h_enc: 6
  h_dec: 11
trainer:
  max_epochs: 50
