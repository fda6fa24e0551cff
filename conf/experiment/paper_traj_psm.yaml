# @package _global_
# The paper's traj_pred row with the PSM arm, as a LOUO multirun over every user present, with every setting
# the paper gives stated here (whatever the task's defaults for new users are):
#   python train.py +experiment=paper_traj_psm data=jigsaws data.root=/path/to/JIGSAWS data.task=Suturing
# (or: make reproduce DATA=/path/to/JIGSAWS TASK=Suturing, which runs all five rows and writes the paper's tables)
defaults:
  - override /task: traj_pred
  - override /model: transformer_traj
  - override /sweep: louo
ensemble: 1                  # a window model is one network
cv:
  val_frac: 0                # as the paper: train on every trial of the other users, test the last epoch
data:
  arm: psm
  hz: 10
  features: group            # the 38 columns of the arm group
trainer:
  max_epochs: 50
task:
  options:                   # the paper's absolute positions
    residual: false
    relative: false
    damped: false
