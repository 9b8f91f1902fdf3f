# The machine: a ~ N(R(theta) x, diag(sigma^2)), the paper's values.
defaults:
  - /schema/policy/policy@_here_

name: rotation
theta0_deg: 0.0
sigma: [0.1, 0.1]
