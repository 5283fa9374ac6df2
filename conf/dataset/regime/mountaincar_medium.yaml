# @package dataset
# Mountain car's medium regime: push along the velocity, 50 % random actions. Measured (20k,
# seed 0): 106 episodes of mean length 187.9 (151..200), 43 reach the goal; return -187.9.
controller: builtin:push  # qmax.data.behaviour.BUILTIN
epsilon: 0.5  # about 40 % of the episodes reach the goal (measured)
