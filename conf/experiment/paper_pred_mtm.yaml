# @package _global_
# The paper's gesture_pred row with the MTM arm, as a LOUO multirun over every user present, with every setting
# the paper gives stated here (whatever the task's defaults for new users are):
#   python train.py +experiment=paper_pred_mtm data=jigsaws data.root=/path/to/JIGSAWS data.task=Suturing
# (or: make reproduce DATA=/path/to/JIGSAWS TASK=Suturing, which runs all five rows and writes the paper's tables)
defaults:
  - override /task: gesture_pred
  - override /model: transformer_pred
  - override /sweep: louo
cv:
  val_frac: 0                # as the paper: train on every trial of the other users, test the last epoch
data:
  arm: mtm
  hz: 10
  features: group            # the 38 columns of the arm group
trainer:
  max_epochs: 40
task:
  options:
    hold_prior: false
    head: classifier
