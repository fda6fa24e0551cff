# @package _global_
# Leave-one-user-out as a multirun: one job per user present in the configured data (B..I for JIGSAWS).
#   python train.py -m sweep=louo data=jigsaws data.root=/path/to/JIGSAWS data.task=Knot_Tying
# Composes with settings and other sweeps: python train.py -m sweep=louo +experiment=window_pred model.N=1,2,4
defaults:
  - override /cv: louo
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      cv.fold: ${louo_users:${data},${cv}}
