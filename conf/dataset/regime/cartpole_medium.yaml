# @package dataset
# Cart-pole's medium regime: the balancing rule with 45 % random actions. Measured (20k, seed 0):
# 80 episodes of mean length 246.9 (13..500), 64 terminal; mean return 236.6.
controller: builtin:balance  # qmax.data.behaviour.BUILTIN
epsilon: 0.45  # mean episode length a few hundred steps (measured)
