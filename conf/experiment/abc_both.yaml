# @package _global_
# A-B-clamp (Smith, Ghazizadeh & Shadmehr 2006) with the two-rate human and the machine (lr 0.1)
# both learning; the machine learns nothing from the clamp's trials. The blocks of abc_human.
# docs/protocols.md.
# python -m torchcoadapt.train experiment=abc_both
defaults:
  - override /human: adaptive

optim:
  lr: 0.1
schedule:
  blocks:
    - {updates: 10, bias_deg: 0}
    - {updates: 100, bias_deg: 30}
    - {updates: 5, bias_deg: -30}
    - {updates: 60, clamp: true}
    - {updates: 40, bias_deg: 30}
train:
  trials_per_update: 20
  population: 32
log:
  figure_every: 0
hydra:
  run:
    dir: outputs/protocols/abc_both
