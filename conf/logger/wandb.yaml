# Weights & Biases (pip install wandb; `wandb login` first, or WANDB_MODE=offline).
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  save_dir: ${paths.output_dir}
  project: surgformer
  name: ${task.name}
  offline: false
