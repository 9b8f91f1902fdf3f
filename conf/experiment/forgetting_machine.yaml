# @package _global_
# Both learn and both forget: the adaptive user and a machine pulled back toward 0 by 1 % a update.
# python -m torchcoadapt.train experiment=forgetting_machine
defaults:
  - override /human: adaptive

optim:
  lr: 0.1
  decay: 0.01
train:
  timeline: person  # each pair's trials in turn, the human learning after every trial; batch: all N at once
  updates: 400
  trials_per_update: 20
  population: 32
log:
  figure_every: 0
hydra:
  run:
    dir: ${tca.run_dir:${oc.select:resume,null},outputs/forgetting_machine/${now:%Y-%m-%d}/${now:%H-%M-%S}}
