# @package _global_
# Acrobot (Gymnasium Acrobot-v1): reward -1 per step, 0 on the step that reaches the goal height
# (terminal); success: the goal within eval.steps steps from the reset distribution.
env:
  name: acrobot  # qmax.envs.ENVS key
rollout:
  horizon: 500  # K: Acrobot-v1's time limit
eval:
  steps: 500  # success: the goal within Acrobot-v1's time limit
  probe_points: 1000  # Figure 1: theta1 over [-pi, pi] (3 actions x 1000 rollouts per iteration)
