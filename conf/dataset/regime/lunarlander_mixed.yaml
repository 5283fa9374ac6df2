# @package dataset
# Lunar lander's mixed regime: 10k random transitions, then the expert regime's. Measured
# (20k, seed 0): 147 episodes of mean length 135 (57..596), 35 reach a return of 200; return -77.6.
defaults:
  - lunarlander_expert
  - _self_
random_part: 0.5  # the first half from the random policy, the second from the expert regime
