# A recorded person (python -m torchcoadapt.play), replayed open-loop: the person is not reacting
# to the new machine. Needs human.path=<session.jsonl>; human.mode=relative by default.
defaults:
  - /schema/human/replay@_here_

name: replay
