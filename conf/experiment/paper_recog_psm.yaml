# @package _global_
# The paper's gesture_recog row with the PSM arm, as a LOUO multirun over every user present, with every setting
# the paper gives stated here (whatever the task's defaults for new users are):
#   python train.py +experiment=paper_recog_psm data=jigsaws data.root=/path/to/JIGSAWS data.task=Suturing
# (or: make reproduce DATA=/path/to/JIGSAWS TASK=Suturing, which runs all five rows and writes the paper's tables)
defaults:
  - override /task: gesture_recog
  - override /model: transformer_recog
  - override /sweep: louo
cv:
  val_frac: 0                # as the paper: train on every trial of the other users, test the last epoch
data:
  augment: {rotate_deg: 0.0, scale: 0.0, time_warp: 0.0}   # whole-trial models only
  arm: psm
  hz: 30
  features: group            # the 38 columns of the arm group
trainer:
  max_epochs: 15
task:
  options:
    decoder: autoregressive  # the paper's decoder, fed its own previous labels at test
    start: random            # the paper's random start vector R
    beam: 1                  # and greedy decoding
