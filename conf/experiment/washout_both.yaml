# @package _global_
# Baseline -> rotation -> washout with the two-rate human and a co-adapting machine (lr 0.1), in
# trials on the person's clock. The after-effect is the error of the first washout trials.
# docs/protocols.md.
# python -m torchcoadapt.train experiment=washout_both   (the batch clock: train.timeline=batch)
defaults:
  - override /human: adaptive

optim:
  lr: 0.1
schedule:
  # Baseline, rotation, washout in trials, as visuomotor-rotation studies count them (e.g.
  # Krakauer, Ghez & Ghilardi 2005, J Neurosci 25:473: blocks of the order of 100 to 200 trials);
  # the lengths are this project's choice: long enough for the slow state (1 / (1 - A_s) = 100
  # trials) to build up and to wash out.
  blocks:
    - {trials: 100, bias_deg: 0}
    - {trials: 200, bias_deg: 30}
    - {trials: 200, bias_deg: 0}
train:
  timeline: person  # each trial in turn, the human learning after every one; batch: all N at once
  trials_per_update: 20
  population: 32
log:
  figure_every: 0
hydra:
  run:
    dir: ${tca.run_dir:${oc.select:resume,null},outputs/washout_both/${now:%Y-%m-%d}/${now:%H-%M-%S}}
