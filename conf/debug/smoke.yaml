# @package _global_
# A tiny run for tests and a quick look: a few updates of a few trials.
train:
  updates: 3
  trials_per_update: 4
  population: 2
log:
  figure_every: 2
  progress: false
schedule:
  max_block: 2  # a protocol's blocks, each cut to 2 updates
