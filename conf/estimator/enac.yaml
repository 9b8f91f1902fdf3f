# Episodic natural actor-critic: returns regressed on the per-trial scores and a constant
# (Peters & Schaal 2008). Its natural gradient needs a larger optim.lr: see docs/estimators.md.
defaults:
  - /schema/estimator/estimator@_here_

name: enac
gamma: 0.5
baseline: optimal
