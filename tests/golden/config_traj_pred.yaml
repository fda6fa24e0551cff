data:
  source: synthetic
  root: null
  task: Suturing
  arm: psm
  features: group
  hz: 10
  t_obs: 1.0
  t_pred: 1.0
  batch_size: 64
  trials_per_batch: 4
  crop_s: null
  pool: []
  pool_mode: joint
  finetune_frac: 0.3
  task_input: false
  augment:
    rotate_deg: 0.0
    scale: 0.0
    time_warp: 0.0
  num_workers: 0
  cache_dir: null
  use_cache: true
  max_bad_fraction: 0.05
  synthetic:
    seed: 0
    users: BCDEFGHI
    trials_per_user: 5
    max_seconds: 30.0
model:
  name: mstcn
  causal: true
  lookahead_s: 0.0
  stages: 4
  layers: 10
  width: 64
  dropout: 0.5
  dual_dilated: false
trainer:
  _target_: lightning.Trainer
  max_epochs: 60
  accelerator: auto
  devices: 1
  strategy: auto
  precision: 32-true
  log_every_n_steps: 20
  enable_progress_bar: null
  enable_model_summary: false
  num_sanity_val_steps: 0
  deterministic: false
  limit_train_batches: null
  limit_val_batches: null
  limit_test_batches: null
cv:
  name: louo
  fold: B
  val_frac: 0.1
callbacks:
  model_checkpoint:
    _target_: lightning.pytorch.callbacks.ModelCheckpoint
    dirpath: ${paths.output_dir}/checkpoints
    filename: best
    monitor: ${task.monitor}
    mode: ${task.monitor_mode}
  last_checkpoint:
    _target_: lightning.pytorch.callbacks.ModelCheckpoint
    dirpath: ${paths.output_dir}/checkpoints
    filename: last
    enable_version_counter: false
  lr_monitor:
    _target_: lightning.pytorch.callbacks.LearningRateMonitor
    logging_interval: step
  epoch_log:
    _target_: surgformer.callbacks.EpochLog
logger:
  tensorboard:
    _target_: lightning.pytorch.loggers.TensorBoardLogger
    save_dir: ${paths.output_dir}
    name: tb
    version: ''
    default_hp_metric: false
ensemble: 3
task:
  name: traj_pred
  metric: test/fde
  monitor: val/fde
  monitor_mode: min
  direction: minimize
  d_enc: ${sum:${input_width:${data.arm},${data.features},${data.pool},${data.task_input}},16}
  d_dec: 22
  options:
    residual: false
    relative: true
    damped: true
    modes: 1
    mode_loss: nll
    hypotheses: cover
    point: mean
seed: 42
ckpt_path: null
reuse: true
test_ckpt: last
optimized_metric: ${task.metric}
optim:
  warmup: 2000
  lr_factor: 1.0
  betas:
  - 0.9
  - 0.98
  eps: 1.0e-09
  lr: 0.0005
  weight_decay: 0.0
paths:
  output_dir: ${hydra:runtime.output_dir}
