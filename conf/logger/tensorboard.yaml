# TensorBoard (the default): <run>/tb/, scalars, hparams and figures; `tensorboard --logdir multirun/<sweep>`.
tensorboard:
  _target_: lightning.pytorch.loggers.TensorBoardLogger
  save_dir: ${paths.output_dir}
  name: tb
  version: ""
  default_hp_metric: false
