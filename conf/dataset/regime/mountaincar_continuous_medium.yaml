# @package dataset
# The medium regime: the built-in controller, half of its actions replaced by random grid actions.
controller: builtin:push  # qmax.data.behaviour.BUILTIN
epsilon: 0.5
