# @package _global_
# Both learn by policy gradient: the pg user (its aim offset) and the machine (theta), one reward.
# python -m torchcoadapt.train experiment=both_pg
defaults:
  - override /human: pg

optim:
  lr: 0.1
train:
  timeline: person  # each pair's trials in turn, the human learning after every trial; batch: all N at once
  updates: 400
  trials_per_update: 20
  population: 32
log:
  figure_every: 0
hydra:
  run:
    dir: ${tca.run_dir:${oc.select:resume,null},outputs/both_pg/${now:%Y-%m-%d}/${now:%H-%M-%S}}
