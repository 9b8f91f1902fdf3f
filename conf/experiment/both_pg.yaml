# @package _global_
# Both learn by policy gradient: the pg user (its aim offset) and the machine (theta), one reward.
# python -m torchcoadapt.train experiment=both_pg
defaults:
  - override /human: pg

optim:
  lr: 0.1
train:
  timeline: batch  # or person: each pair's trials in turn, the human learning after every trial
  updates: 400
  trials_per_update: 20
  population: 32
log:
  figure_every: 0
hydra:
  run:
    dir: outputs/coadapt/${train.timeline}/both_pg
