# submitit's local executor: the cluster code path, run as separate processes on this machine (tests use it).
defaults:
  - submitit_local
timeout_min: 60
cpus_per_task: 1
gpus_per_node: 0
