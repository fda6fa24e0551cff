# @package _global_
# Every fold of cv=files or cv=group_kfold as a multirun (as sweep=louo does for users):
#   python train.py -m cv=group_kfold cv.k=4 sweep=folds
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      cv.fold: ${cv_folds:${data},${cv}}
