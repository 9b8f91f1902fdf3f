# @package _global_
# Tracking a drifting twist with the two-rate human and the machine (lr 0.1) together, on the
# person's clock. docs/protocols.md.
# python -m torchcoadapt.train experiment=drift_both   (the batch clock: train.timeline=batch)
defaults:
  - override /human: adaptive

optim:
  lr: 0.1
schedule:
  # A sinusoidal drift of the twist, 20 deg amplitude, a period of 30 updates (600 trials), two
  # periods; the twist steps once per update. No single study fixes these: the period is slow
  # against the fast state (about 12 trials) and of the order of the slow one (100 trials).
  blocks:
    - {updates: 60, bias_deg: 0, drift: {kind: sinusoid, amplitude: 20, period: 30}}
train:
  timeline: person  # each trial in turn, the human learning after every one; batch: all N at once
  trials_per_update: 20
  population: 32
log:
  figure_every: 0
hydra:
  run:
    dir: ${tca.run_dir:${oc.select:resume,null},outputs/drift_both/${now:%Y-%m-%d}/${now:%H-%M-%S}}
