# @package dataset
# The continuous car's mixed regime: 10k random transitions, then the expert regime's. Measured
# (20k, seed 0): 133 episodes of mean length 149.8, 123 reach the goal; mean return 82.5.
defaults:
  - mountaincar_continuous_expert
  - _self_
random_part: 0.5  # the first half from the random policy, the second from the expert regime
