# @package dataset
# Lunar lander's medium regime: Gymnasium's heuristic lander, 20 % random actions. Measured
# (20k, seed 0): 68 episodes of mean length 287 (72..1000), 24 reach a return of 200; return 90.5.
controller: builtin:heuristic  # qmax.data.behaviour.BUILTIN
epsilon: 0.2  # about a third of the episodes reach a return of 200 (measured)
