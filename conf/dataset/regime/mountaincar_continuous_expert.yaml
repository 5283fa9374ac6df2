# @package dataset
# The continuous car's expert regime: full force along the velocity (on the grid: exactly -1 or
# +1), 5 % random grid forces. Measured (20k, seed 0): 248 episodes of mean length 80.5
# (75..112), all reach the goal; mean return 92.2 (random data: 20 episodes of 999 steps, none).
controller: builtin:push  # qmax.data.behaviour.BUILTIN
epsilon: 0.05  # a few random actions
