# @package dataset
# Lunar lander's expert regime: Gymnasium's heuristic lander, 5 % random actions. Measured
# (20k, seed 0): 68 episodes of mean length 294 (84..1000), 49 reach a return of 200; return 187.5.
controller: builtin:heuristic  # qmax.data.behaviour.BUILTIN
epsilon: 0.05  # a few random actions
