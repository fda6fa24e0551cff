# python train.py +callbacks=early_stopping: the default callbacks plus early stopping on the validation
# trials of the training users (needs cv.val_frac > 0); pair with test_ckpt=best.
defaults:
  - default
early_stopping:
  _target_: lightning.pytorch.callbacks.EarlyStopping
  monitor: ${task.monitor}
  mode: ${task.monitor_mode}
  patience: 10
