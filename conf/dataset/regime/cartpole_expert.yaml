# @package dataset
# Cart-pole's expert regime: the LQR balancing rule, 5 % random actions. Measured (20k, seed 0):
# 40 episodes, every one 500 steps (the time limit), no terminal transition; mean return 499.1.
controller: builtin:balance  # qmax.data.behaviour.BUILTIN
epsilon: 0.05  # a few random actions
