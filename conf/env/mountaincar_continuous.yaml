# @package _global_
# Mountain car, continuous (Gymnasium MountainCarContinuous-v0 equations and reward; a force in
# [-1, 1], taken over a grid of 21 candidate forces): reward 100 at the goal (position >= 0.45,
# velocity >= 0) minus 0.1 a^2 every step; success: the goal within 999 steps from its reset.
env:
  name: mountaincar_continuous  # qmax.envs.GRIDDED key
rollout:
  horizon: 999  # K: MountainCarContinuous-v0's time limit
eval:
  steps: 999  # success: the goal within MountainCarContinuous-v0's time limit
  probe_points: 200  # Figure 1: position over [-1.2, 0.6] (21 actions x 200 rollouts per iteration)
