# The linear machine: a ~ N(M x, diag(sigma^2)), a full 2 x 2 matrix per learner (D = 4).
# m0: the start [m11, m12, m21, m22] (null: the identity); gain: fixed (|M|_F = sqrt 2) or free.
defaults:
  - /schema/policy/policy@_here_

name: linear
m0: null
gain: fixed
sigma: [0.1, 0.1]
