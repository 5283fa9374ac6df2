# @package dataset
# The pendulum's expert regime: the swing-up controller (energy shaping, then LQR) rounded to the
# grid's nearest torque, 5 % random grid torques. Measured (20k, seed 0): 100 episodes of 200
# steps, all upright and still at the end; mean return -166.5 (random data: -1225.6, none).
controller: builtin:swing_up  # qmax.data.behaviour.BUILTIN
epsilon: 0.05  # a few random actions
