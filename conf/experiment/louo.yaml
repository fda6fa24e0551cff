# @package _global_
# Leave-one-user-out as a multirun: one job per user present in the configured data (B..I for JIGSAWS).
# Composes with other sweeps: python train.py -m +experiment=louo task=gesture_pred model.N=1,2,4
defaults:
  - override /cv: louo
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      cv.fold: ${louo_users:${data}}
