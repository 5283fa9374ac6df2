# @package dataset
# Mountain car's mixed regime: 10k random transitions, then the expert regime's. Measured
# (20k, seed 0): 125 episodes of mean length 159.1 (86..200), 75 reach the goal; return -159.1.
defaults:
  - mountaincar_expert
  - _self_
random_part: 0.5  # the first half from the random policy, the second from the expert regime
