# The task of the paper: a 70 x 70 screen, a joystick twisted by 10 degrees. The values are the
# defaults of torchcoadapt.model.task.TaskParams, the one list of the task's constants.
defaults:
  - /schema/env/env@_here_
