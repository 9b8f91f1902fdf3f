# The task of the paper: a 70 x 70 screen, a joystick twisted by 10 degrees.
defaults:
  - /schema/env/env@_here_

bias_deg: 10.0
max_steps: 200
screen: 70.0
object_radius: 0.5
target_radius: 1.0
v_max: 1.0
dt: 1.0
