# @package _global_
# Both learn: the adaptive (two-rate, forgetting) user and the machine (lr 0.1, no forgetting).
# python -m torchcoadapt.train experiment=both_adaptive
defaults:
  - override /human: adaptive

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
    dir: ${tca.run_dir:${oc.select:resume,null},outputs/both_adaptive/${now:%Y-%m-%d}/${now:%H-%M-%S}}
