# @package dataset
# Cart-pole's mixed regime: 10k random transitions (the paper data's first), then the expert
# regime's. Measured (20k, seed 0): 467 episodes of mean length 42.8 (9..500); mean return 40.2.
defaults:
  - cartpole_expert
  - _self_
random_part: 0.5  # the first half from the random policy, the second from the expert regime
