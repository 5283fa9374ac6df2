# @package _global_
# Pendulum (Gymnasium Pendulum-v1 equations and reward; a continuous torque in [-2, 2], taken
# over a grid of 21 candidate torques): swing up and hold. Success: upright and still
# (|angle| < 0.1 rad, |velocity| < 0.5 rad/s) in each of the last 50 of 200 steps.
env:
  name: pendulum  # qmax.envs.GRIDDED key
rollout:
  horizon: 200  # K: Pendulum-v1's time limit
eval:
  steps: 200  # an episode of Pendulum-v1's time limit, scored on its last 50 states
  probe_points: 200  # Figure 1: the angle over [-pi, pi] (21 actions x 200 rollouts per iteration)
