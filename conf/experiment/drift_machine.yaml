# @package _global_
# Tracking a drifting twist: the rotation follows a sinusoid of 20 deg amplitude and a period of
# 150 updates around 0, two periods long; the machine alone (the ideal human, rotation machine lr 0.1).
# docs/protocols.md.
# python -m torchcoadapt.train experiment=drift_machine
defaults:
  - override /human: ideal

optim:
  lr: 0.1
schedule:
  blocks:
    - {updates: 300, bias_deg: 0, drift: {kind: sinusoid, amplitude: 20, period: 150}}
train:
  trials_per_update: 20
  population: 32
log:
  figure_every: 0
hydra:
  run:
    dir: outputs/protocols/drift_machine
