# @package dataset
# The expert regime: the built-in controller (rounded to the grid's nearest action), 5 % random
# grid actions.
controller: builtin:push  # qmax.data.behaviour.BUILTIN
epsilon: 0.05  # a few random actions
