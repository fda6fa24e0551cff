# @package _global_
# The paper's gesture_recog row with the MTM arm, as a LOUO multirun over every user present (paper's settings from task/gesture_recog).
#   python train.py +experiment=paper_recog_mtm data=jigsaws data.root=/path/to/JIGSAWS data.task=Suturing
# (or: make reproduce DATA=/path/to/JIGSAWS TASK=Suturing, which runs all five rows and writes the paper's tables)
defaults:
  - override /task: gesture_recog
  - override /cv: louo
cv:
  val_frac: 0                # as the paper: train on every trial of the other users, test the last epoch
task:
  options:
    decoder: autoregressive  # the paper's decoder, fed its own previous labels at test
    start: random            # the paper's random start vector R
    beam: 1                  # and greedy decoding
data:
  arm: mtm
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      cv.fold: ${louo_users:${data}}
