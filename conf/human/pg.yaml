# A user who learns by reward as the machine does: its aim offset phi by episodic REINFORCE with
# the optimal baseline, from the paper's reward; Gaussian exploration on its aim each trial.
# Its values are the defaults of torchcoadapt.model.human_models.PGHumanParams.
defaults:
  - /schema/human/pg@_here_

name: pg
