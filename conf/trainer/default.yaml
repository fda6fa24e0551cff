_target_: lightning.Trainer
max_epochs: 15               # set by the task
accelerator: auto            # cpu | gpu | auto
devices: 1                   # GPUs per job; >1 with strategy=ddp
strategy: auto
precision: 32-true
log_every_n_steps: 20
enable_progress_bar: null    # null: a bar on a terminal, one line an epoch (callbacks.epoch_log) in a log file
enable_model_summary: false
num_sanity_val_steps: 0
deterministic: false
limit_train_batches: null    # e.g. 0.1 or 20 for a quick look
limit_val_batches: null
limit_test_batches: null
