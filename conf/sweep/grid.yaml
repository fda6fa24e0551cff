# @package _global_
# The paper's grid search: N in {1,2,4} x the head counts that divide d_enc / d_dec, on the shuffled 70/30
# window split (optimistic: overlapping windows on both sides; choose with it, report LOUO).
#   python train.py sweep=grid task=gesture_pred
# Head counts are the divisors of the task's d_enc / d_dec (38/16 gesture tasks, 54/22 trajectory). A list of your
# own on the command line (model.h_enc=1,2,4) replaces the grid's and may hold invalid ones: those jobs are skipped and listed in report.md.
defaults:
  - override /cv: holdout
  - override /model: transformer   # the paper's grid is over its window Transformer
data:
  features: group            # the 38 columns of the arm group, as the paper
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      model.N: 1,2,4
      model.h_enc: ${divisors:${task.d_enc}}
      model.h_dec: ${divisors:${task.d_dec}}
