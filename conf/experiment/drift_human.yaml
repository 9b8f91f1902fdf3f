# @package _global_
# Tracking a drifting twist with the two-rate human alone (the machine frozen), on the person's
# clock. docs/protocols.md.
# python -m torchcoadapt.train experiment=drift_human   (the batch clock: train.timeline=batch)
defaults:
  - override /human: adaptive

optim:
  lr: 0.0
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
    dir: ${tca.run_dir:${oc.select:resume,null},outputs/drift_human/${now:%Y-%m-%d}/${now:%H-%M-%S}}
