# @package _global_
# The machine learns alone: the paper's run (ideal human, lr 0.1, 100 trials per update).
# python -m torchcoadapt.train experiment=machine_alone
defaults:
  - override /human: ideal

train:
  timeline: batch  # or person: each pair's trials in turn, the human learning after every trial
  updates: 100
  trials_per_update: 100
  population: 32
hydra:
  run:
    dir: outputs/coadapt/${train.timeline}/machine_alone
