# @package dataset
# Acrobot's expert regime: energy pumping (torque along dtheta2), 5 % random actions. Measured
# (20k, seed 0): 203 episodes of mean length 97.8 (65..500), 202 reach the goal; return -96.8.
controller: builtin:swing_up  # qmax.data.behaviour.BUILTIN
epsilon: 0.05  # a few random actions
