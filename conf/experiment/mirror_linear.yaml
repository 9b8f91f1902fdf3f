# @package _global_
# A mirror reversal (left-right: the reflection about the vertical axis) with the ideal human and
# the linear machine. The linear machine can learn the reflection M* = diag(-1, 1); no rotation
# undoes a mirror (every theta leaves a mean direction error of 90 deg). docs/protocols.md.
# python -m torchcoadapt.train experiment=mirror_linear
defaults:
  - override /policy: linear

env:
  distortion: mirror
  mirror_deg: 90.0
train:
  updates: 150
  trials_per_update: 100
  population: 16
log:
  figure_every: 0
hydra:
  run:
    dir: ${tca.run_dir:${oc.select:resume,null},outputs/mirror_linear/${now:%Y-%m-%d}/${now:%H-%M-%S}}
