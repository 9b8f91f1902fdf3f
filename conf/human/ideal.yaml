# The paper's scripted user: full speed straight at the target, unaware of the twist.
defaults:
  - /schema/human/ideal@_here_

name: ideal
