# A user who learns by reward as the machine does: its aim offset phi by episodic REINFORCE with
# the optimal baseline, from the paper's reward; Gaussian exploration on its aim each trial.
defaults:
  - /schema/human/pg@_here_

name: pg
sigma_deg: 2.0
lr: 0.05
decay: 0.0
phi0_deg: 0.0
planning_deg: 0.0
execution_deg: 0.0
signal_dependent: 0.0
