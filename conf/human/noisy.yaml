# The ideal user with motor noise: planning noise on the aim (per trial), execution noise on the
# command (per step); SDs (van Beers 2009) are the defaults of NoisyHumanParams.
defaults:
  - /schema/human/noisy@_here_

name: noisy
