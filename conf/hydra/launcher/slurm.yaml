# @package hydra.launcher
# A ready SLURM launcher: one job per sweep cell, one CPU each.
#   python -m torchcoadapt.train -m hydra/launcher=slurm hydra.launcher.partition=<yours> resume=auto seed=0,1,2,3
# Preemption and time limits: SLURM sends SIGUSR2 signal_delay_s before the limit (and at
# preemption where the cluster sets PreemptParameters=send_user_signal); the run finishes its
# update, writes checkpoint.pt, and submitit requeues the job (up to max_num_timeout times after
# time limits); with resume=auto the requeued job continues from that checkpoint.
# Any key of Hydra's submitit_slurm launcher can be overridden the same way (account, qos, gres, ...).
defaults:
  - submitit_slurm

timeout_min: 60
nodes: 1
tasks_per_node: 1
cpus_per_task: 1
mem_gb: 4
array_parallelism: 256
signal_delay_s: 120
max_num_timeout: 10
additional_parameters:
  requeue: true  # sbatch --requeue: the job may be requeued (preemption, node failure, scontrol requeue)
# torch reads OMP_NUM_THREADS when it starts: one thread per one-CPU job.
setup:
  - export OMP_NUM_THREADS=1
