# @package _global_
# A-B-clamp with the two-rate human alone (the machine frozen): baseline, A (+30 deg), B (-30 deg)
# until the net compensation is back near 0, error clamp (spontaneous recovery), then A again
# (savings), in trials on the person's clock. docs/protocols.md.
# python -m torchcoadapt.train experiment=abc_human   (the batch clock: train.timeline=batch)
defaults:
  - override /human: adaptive

optim:
  lr: 0.0
schedule:
  # Smith, Ghazizadeh & Shadmehr 2006 (PLoS Biol 4:e179): a long A (about 200 trials), a brief B,
  # then error-clamp trials; B lasts until the net adaptation is back near 0, which this model's
  # fast rate reaches in about 5 trials (the 20 of the paper are a force field's). The baseline and
  # the second A (savings) are this project's.
  blocks:
    - {trials: 20, bias_deg: 0}
    - {trials: 200, bias_deg: 30}
    - {trials: 5, bias_deg: -30}
    - {trials: 150, clamp: true}
    - {trials: 100, bias_deg: 30}
train:
  timeline: person  # each trial in turn, the human learning after every one; batch: all N at once
  trials_per_update: 5  # the machine steps every 5 trials; B's 5 trials are one update
  population: 32
log:
  figure_every: 0
hydra:
  run:
    dir: ${tca.run_dir:${oc.select:resume,null},outputs/abc_human/${now:%Y-%m-%d}/${now:%H-%M-%S}}
