# @package dataset
# The pendulum's medium regime: the swing-up controller, half of its torques random. Measured
# (20k, seed 0): 10 of 100 episodes upright and still at the end; mean return -501.7.
controller: builtin:swing_up  # qmax.data.behaviour.BUILTIN
epsilon: 0.5  # half the actions random
