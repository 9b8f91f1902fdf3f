# A user who adapts to the twist: the two-rate state-space model (Smith et al. 2006) with the
# visuomotor-rotation values of McDougle's simulations, driven by the initial-direction error.
defaults:
  - /schema/human/adaptive@_here_

name: adaptive
rates: two
a_fast: 0.92
b_fast: 0.10
a_slow: 0.99
b_slow: 0.035
error_clip_deg: null
trial_mapping: mean
x0_deg: 0.0
planning_deg: 1.0
execution_deg: 3.0
signal_dependent: 0.0
