# @package _global_
# Trajectory prediction: both tooltips' positions over the next second at 10 Hz, errors in mm, fed the ground-truth
# future gestures as in the paper (the cascade feeds the predictor's). Default: 3 MS-TCNs over the trial so far,
# per-frame displacements, a correction to damped constant velocity, the 38 columns of the arm group, 60 epochs;
# why: docs/results.md#trajectory-prediction. One switch away:
#   +experiment=window_traj       the paper's one-second-window Transformer (N=1, h_enc=6, h_dec=11, 50 epochs)
#   +experiment=paper_traj_psm    the same with every setting of the paper's row, as a LOUO multirun
# The task's options (task.options.*: type, range, meaning) are TrajectoryOptions in surgformer/tasks/trajectory.py.
defaults:
  - _self_
  - /options@task.options: traj_pred
  - override /model: mstcn
ensemble: 3                  # 3 MS-TCNs averaged (K modes each: one mixture of their 3 x K); window models need 1
task:
  name: traj_pred
  metric: test/fde           # Euclidean error of both tooltips at the last step (mm); the paper's per-axis and d
                             # metrics (test/mae_d, ...) and ADE are in metrics.json too
  monitor: val/fde
  monitor_mode: min
  direction: minimize
  d_enc: ${sum:${input_width:${data}},16}
                             # the kinematic features (+ the task indicator) + 16 one-hot gestures
  d_dec: 22                  # 6 positions + 16 one-hot gestures
data:
  hz: 10
  arm: psm
trainer:
  max_epochs: 60
