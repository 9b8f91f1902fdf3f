# The single-rate state-space user x' = A x + B e (Thoroughman & Shadmehr 2000): the adaptive
# human with its fast state switched off; A and B are a_slow and b_slow (only what differs from
# AdaptiveHumanParams is listed).
defaults:
  - /schema/human/adaptive@_here_

name: adaptive
rates: one
b_slow: 0.15
