# Episodic REINFORCE with the per-element optimal baseline (the paper's Table 1).
defaults:
  - /schema/estimator/estimator@_here_

name: reinforce
gamma: 0.5
baseline: optimal
