# @package _global_
# Baseline -> rotation -> washout: 30 updates without a twist, 100 under a 30 deg rotation, 60
# without again; the two-rate human alone (the machine frozen). The after-effect is the error of the first washout updates.
# docs/protocols.md.
# python -m torchcoadapt.train experiment=washout_human
defaults:
  - override /human: adaptive

optim:
  lr: 0.0
schedule:
  blocks:
    - {updates: 30, bias_deg: 0}
    - {updates: 100, bias_deg: 30}
    - {updates: 60, bias_deg: 0}
train:
  trials_per_update: 20
  population: 32
log:
  figure_every: 0
hydra:
  run:
    dir: outputs/protocols/washout_human
