# @package dataset
# The mixed regime: 10k random transitions, then the expert regime's.
defaults:
  - mountaincar_continuous_expert
  - _self_
random_part: 0.5  # the first half from the random policy, the second from the expert regime
