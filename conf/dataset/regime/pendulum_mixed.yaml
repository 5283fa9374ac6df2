# @package dataset
# The pendulum's mixed regime: 10k random transitions, then the expert regime's. Measured (20k,
# seed 0): 50 of 100 episodes upright and still at the end; mean return -685.2.
defaults:
  - pendulum_expert
  - _self_
random_part: 0.5  # the first half from the random policy, the second from the expert regime
