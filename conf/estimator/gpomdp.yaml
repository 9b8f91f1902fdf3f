# G(PO)MDP: each discounted reward weighted by the scores up to its own step, with the
# time-indexed per-element optimal baseline (Peters & Schaal 2008). See docs/estimators.md.
defaults:
  - /schema/estimator/estimator@_here_

name: gpomdp
gamma: 0.5
baseline: optimal
