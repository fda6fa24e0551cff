# @package _global_
# Optuna (TPE) over the same space as the grid, on the shuffled holdout split; direction from task.monitor_mode.
#   python train.py sweep=optuna task=gesture_pred hydra.sweeper.n_trials=20
defaults:
  - override /cv: holdout
  - override /model: transformer   # the paper's grid is over its window Transformer
  - override /hydra/sweeper: optuna
data:
  features: group
hydra:
  mode: MULTIRUN
  sweeper:
    direction: ${task.direction}
    n_trials: 20
    n_jobs: 1
    sampler:
      seed: ${seed}
    params:
      model.N: choice(1, 2, 4)
      model.h_enc: choice(${divisors:${task.d_enc}})
      model.h_dec: choice(${divisors:${task.d_dec}})
