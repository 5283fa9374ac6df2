# @package dataset
# Acrobot's mixed regime: 10k random transitions, then the expert regime's. Measured (20k,
# seed 0): 128 episodes of mean length 156.1 (65..500), 108 reach the goal; return -155.2.
defaults:
  - acrobot_expert
  - _self_
random_part: 0.5  # the first half from the random policy, the second from the expert regime
