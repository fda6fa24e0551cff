# @package _global_
# The paper's gesture_pred row with the MTM arm, as a LOUO multirun over every user present (paper's settings from task/gesture_pred).
#   python train.py +experiment=paper_pred_mtm data=jigsaws data.root=/path/to/JIGSAWS data.task=Suturing
# (or: make reproduce DATA=/path/to/JIGSAWS TASK=Suturing, which runs all five rows and writes the paper's tables)
defaults:
  - override /task: gesture_pred
  - override /cv: louo
cv:
  val_frac: 0                # as the paper: train on every trial of the other users, test the last epoch
data:
  arm: mtm
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      cv.fold: ${louo_users:${data}}
