# @package _global_
# A-B-clamp (Smith, Ghazizadeh & Shadmehr 2006), the two-rate human alone (the machine frozen):
# baseline, A (+30 deg) until adapted, B (-30 deg) until the net compensation is back near 0,
# error clamp (spontaneous recovery), then A again (savings). docs/protocols.md.
# python -m torchcoadapt.train experiment=abc_human
defaults:
  - override /human: adaptive

optim:
  lr: 0.0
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
    dir: outputs/protocols/abc_human
