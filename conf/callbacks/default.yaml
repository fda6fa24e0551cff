# Lightning callbacks of every run, instantiated from config (name: {_target_: ..., args}). Add one from the
# command line (+callbacks.early_stopping._target_=... or the ready ones: +callbacks=early_stopping), drop one
# with ~callbacks.epoch_log.
model_checkpoint:            # checkpoints/best.ckpt (by task.monitor on the validation trials) and last.ckpt
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: best
  save_last: true
  monitor: ${task.monitor}   # dropped when the run has no validation trials (cv.val_frac=0)
  mode: ${task.monitor_mode}
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
epoch_log:                   # one line per epoch where no progress bar is shown (a log file, a cluster job)
  _target_: surgformer.callbacks.EpochLog
