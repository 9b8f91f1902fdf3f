# A user who adapts to the twist: the two-rate state-space model (Smith et al. 2006) with the
# visuomotor-rotation values of McDougle's simulations, driven by the initial-direction error.
# Its values are the defaults of torchcoadapt.model.human_models.AdaptiveHumanParams (this file
# lists only what differs from them).
defaults:
  - /schema/human/adaptive@_here_

name: adaptive
