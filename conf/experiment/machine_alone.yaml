# @package _global_
# The machine learns alone: the paper's run (ideal human, lr 0.1, 100 trials per update).
# python -m torchcoadapt.train experiment=machine_alone
defaults:
  - override /human: ideal

train:
  updates: 100
  trials_per_update: 100
  population: 32
hydra:
  run:
    dir: outputs/coadapt/machine_alone
