# The single-rate state-space user x' = A x + B e (Thoroughman & Shadmehr 2000): the adaptive
# human with its fast state switched off; A and B are a_slow and b_slow.
defaults:
  - /schema/human/adaptive@_here_

name: adaptive
rates: one
a_slow: 0.99
b_slow: 0.15
error_clip_deg: null
trial_mapping: mean
x0_deg: 0.0
planning_deg: 1.0
execution_deg: 3.0
signal_dependent: 0.0
