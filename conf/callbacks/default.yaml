# Lightning callbacks of every run, instantiated from config (name: {_target_: ..., args}). Add one from the
# command line (+callbacks.early_stopping._target_=... or the ready ones: +callbacks=early_stopping), drop one
# with ~callbacks.epoch_log.
model_checkpoint:            # checkpoints/best.ckpt: the epoch with the best task.monitor on the validation trials
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: best
  monitor: ${task.monitor}   # left out when the run has no validation trials (cv.val_frac=0)
  mode: ${task.monitor_mode}
last_checkpoint:             # checkpoints/last.ckpt, every epoch: what ckpt_path=last resumes and test_ckpt=last tests
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: last
  enable_version_counter: false
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
epoch_log:                   # one line per epoch where no progress bar is shown (a log file, a cluster job): the
  _target_: surgformer.callbacks.EpochLog   # training loss, the monitored metric and the time
  monitor: ${task.monitor}
