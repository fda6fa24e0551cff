# surgformer main config: `python train.py` trains gesture recognition on the embedded synthetic JIGSAWS.
defaults:
  - data: synthetic
  - model: transformer
  - trainer: default
  - cv: louo
  - callbacks: default       # conf/callbacks/: add one from the command line, e.g. +callbacks=early_stopping
  - logger: tensorboard      # conf/logger/: tensorboard | csv | wandb | many (tensorboard + csv) | none
  - task: gesture_recog      # after data/model/trainer: a task sets its data (rate, features), epochs and model;
                             # a model's own keys are in conf/model/<name>.yaml only
  - sweep: null              # conf/sweep/: louo | loso | grid | optuna (python train.py -m sweep=louo ...)
  - _self_
# +debug=tiny (conf/debug/): one short epoch on a small synthetic set, for quick looks (tests use conftest's)
# +experiment=... (conf/experiment/): settings (window_*: a task's window Transformer; paper_*: the paper's rows)

seed: 42                     # null = random (recorded in metrics.json); 0 is a valid seed
# ensemble: K (set by each task's config, conf/task/): K > 1 (whole-trial models) trains K models side by side,
# each its own initialisation, on the same batches; their posteriors / forecasts averaged (docs/tasks.md)
ckpt_path: null              # resume: ckpt_path=last hydra.run.dir=<the run's folder>, or a .ckpt path
reuse: true                  # a re-run sweep reuses a job done on the same config, data and code; false: train
                             # every job again (docs/sweeps.md)
test_ckpt: last              # last (the paper: fixed epochs) | best (by task.monitor on the validation trials)
optimized_metric: ${task.metric}   # what train() returns to sweepers

optim:
  # window models: Adam(0.9, 0.98, 1e-9) with lr = lr_factor * d_dec^-0.5 * min(s^-0.5, s * warmup^-1.5) (the paper)
  warmup: 2000
  lr_factor: 1.0
  betas: [0.9, 0.98]
  eps: 1.0e-9
  lr: 5.0e-4                 # whole-trial models: Adam at this constant rate (MS-TCN's)
  weight_decay: 0.0          # L2 penalty of Adam, both kinds of model

paths:
  output_dir: ${hydra:runtime.output_dir}

hydra:
  output_subdir: .hydra-pending  # Hydra's record of the job; renamed .hydra once the run is accepted (a refused
                                 # run leaves the folder's .hydra as it was)
  run:
    dir: outputs/${task.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${unique_dir:multirun/${now:%Y-%m-%d_%H-%M-%S}}   # -2, -3... when two sweeps start in the same second
    subdir: ${job_dir:${hydra.job.override_dirname}}       # e.g. cv.fold=C,model.N=2,task=gesture_pred
  callbacks:
    report:
      _target_: surgformer.report.callback.ReportCallback  # report.md / report.csv when a multirun ends
  job:
    chdir: false
    config:
      override_dirname:
        kv_sep: "="
        item_sep: ","
        exclude_keys: [trainer.enable_progress_bar]
