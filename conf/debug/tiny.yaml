# @package _global_
# A tiny run for quick looks (python train.py +debug=tiny): 8 users x 2 synthetic trials of 12 s, one
# short epoch, short warm-up, a few test batches.
data:
  synthetic:
    trials_per_user: 2
    max_seconds: 12
trainer:
  max_epochs: 1
  limit_train_batches: 5
  limit_test_batches: 5
optim:
  warmup: 100
