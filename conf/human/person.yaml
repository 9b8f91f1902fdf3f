# A simulated participant with a person's timing: the noisy user (planning 1 deg, execution 3 deg;
# van Beers 2009) who makes no command for a reaction time after each target appears, then a
# command that ramps up, and sometimes hesitates. Reaction: 240 ms, a simple reaction (Card,
# Moran & Newell 1983; people start a reach 200-400 ms after its target appears). The ramp and
# the hesitations are this project's choice, not measured values. Times count at human.step_hz
# (20 Hz, play's step rate): 5 steps of reaction, 2 of ramp, a 4-step pause in one trial of 5.
defaults:
  - /schema/human/noisy@_here_

name: noisy
reaction_ms: 240.0
ramp_ms: 100.0
pause_prob: 0.2
pause_ms: 200.0
