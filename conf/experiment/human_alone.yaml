# @package _global_
# The human learns alone: the adaptive (two-rate) user, the machine frozen at theta = 0 (lr 0).
# Its compensation should settle at the model's fixed point r S / (1 + S) = 8.26 deg.
# python -m torchcoadapt.train experiment=human_alone
defaults:
  - override /human: adaptive

optim:
  lr: 0.0
train:
  timeline: person  # each pair's trials in turn, the human learning after every trial; batch: all N at once
  updates: 300
  trials_per_update: 20
  population: 32
log:
  figure_every: 0
hydra:
  run:
    dir: ${tca.run_dir:${oc.select:resume,null},outputs/human_alone/${now:%Y-%m-%d}/${now:%H-%M-%S}}
