# theta <- theta + lr g, the paper's alpha = 0.1.
defaults:
  - /schema/optim/optim@_here_

name: sgd
lr: 0.1
