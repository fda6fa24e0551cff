# @package _global_
# Leave-one-supertrial-out as a multirun: one job per trial number present in the configured data (1..5 for
# JIGSAWS). Beside sweep=louo it separates "new trials of known surgeons" from "a new surgeon".
#   python train.py -m sweep=loso task=traj_pred
defaults:
  - override /cv: loso
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      cv.fold: ${loso_trials:${data}}
