# The ideal user with motor noise: planning noise on the aim (per trial), execution noise on the
# command (per step); SDs from ../shared/notes/human-models.md (van Beers 2009).
defaults:
  - /schema/human/noisy@_here_

name: noisy
planning_deg: 1.0
execution_deg: 3.0
signal_dependent: 0.0
