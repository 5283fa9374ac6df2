# @package dataset
# The continuous car's medium regime: the pushing controller, half of its forces random.
# Measured (20k, seed 0): 129 episodes of mean length 154.4 (92..262), all reach the goal;
# mean return 89.5.
controller: builtin:push  # qmax.data.behaviour.BUILTIN
epsilon: 0.5  # half the actions random
