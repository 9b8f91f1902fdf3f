# Episodic natural actor-critic: returns regressed on the per-trial scores and a constant
# (Peters & Schaal 2008). Its natural gradient is about F = <psi^2> (~3500) times smaller than
# the vanilla one: scale optim.lr up and estimator.tol down by F, see docs/estimators.md.
defaults:
  - /schema/estimator/estimator@_here_

name: enac
gamma: 0.5
baseline: optimal
