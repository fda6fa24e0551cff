# SLURM through hydra-submitit-launcher: python train.py -m hydra/launcher=slurm sweep=louo task=gesture_pred
# Each job is one sbatch job; keys are submitit's (see hydra-submitit-launcher's docs).
defaults:
  - submitit_slurm
partition: null              # e.g. gpu
timeout_min: 120
gpus_per_node: 1             # with trainer.accelerator=gpu trainer.devices=1 (or more, with trainer.strategy=ddp)
tasks_per_node: 1            # set to trainer.devices for DDP
cpus_per_task: 4
mem_gb: 16
nodes: 1
array_parallelism: 16        # jobs of the sweep running at once
additional_parameters: {}    # e.g. {account: mylab, qos: normal}
