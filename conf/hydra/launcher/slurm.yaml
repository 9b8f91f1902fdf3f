# @package hydra.launcher
# A ready SLURM launcher: one job per sweep cell, one CPU each.
#   python -m torchcoadapt.train -m hydra/launcher=slurm hydra.launcher.partition=<yours> seed=0,1,2,3
# Any key of Hydra's submitit_slurm launcher can be overridden the same way (account, qos, gres, ...).
defaults:
  - submitit_slurm

timeout_min: 60
nodes: 1
tasks_per_node: 1
cpus_per_task: 1
mem_gb: 4
array_parallelism: 256
# torch reads OMP_NUM_THREADS when it starts: one thread per one-CPU job.
setup:
  - export OMP_NUM_THREADS=1
