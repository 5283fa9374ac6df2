# @package dataset
# Acrobot's medium regime: energy pumping with 70 % random actions. Measured (20k, seed 0): 82
# episodes of mean length 241.7 (123..500), 80 reach the goal; mean return -240.7.
controller: builtin:swing_up  # qmax.data.behaviour.BUILTIN
epsilon: 0.7  # mean episode length a few hundred steps (measured)
