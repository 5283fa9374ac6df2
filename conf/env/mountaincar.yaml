# @package _global_
# Mountain car (Gymnasium MountainCar-v0): reward -1 per step; terminal at the goal
# (position >= 0.5, velocity >= 0); success: the goal within eval.steps steps from its reset.
env:
  name: mountaincar  # qmax.envs.ENVS key
rollout:
  horizon: 200  # K: MountainCar-v0's time limit
eval:
  steps: 200  # success: the goal within MountainCar-v0's time limit
  probe_points: 1000  # Figure 1: position over [-1.2, 0.6] (3 actions x 1000 rollouts per iteration)
