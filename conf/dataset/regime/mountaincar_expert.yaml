# @package dataset
# Mountain car's expert regime: push along the velocity, 5 % random actions. Measured (20k,
# seed 0): 146 episodes of mean length 136.3 (85..190), all reach the goal; return -136.3.
controller: builtin:push  # qmax.data.behaviour.BUILTIN
epsilon: 0.05  # a few random actions
