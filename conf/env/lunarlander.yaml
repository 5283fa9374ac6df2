# @package _global_
# Lunar lander (Gymnasium LunarLander-v3, discrete; the box2d extra): no equations here, so the
# learned model (chosen here) with its reward and termination learned; success: an episode's
# return in Gymnasium itself reaches 200 (its reward_threshold).
defaults:
  - override /dynamics: learned  # the only model there is for it
env:
  name: lunarlander  # qmax.envs.OBSERVED key
dynamics:
  reward: learned  # Gymnasium's reward, as logged: no formula of the observation gives its -100 / +100
  termination: learned  # a crash and a landing are contact events
rollout:
  horizon: 300  # K: a heuristic landing takes ~240 steps; gamma^300 = 0.05
eval:
  episodes: 100  # episodes in Gymnasium itself (~50 us a step of its physics): reset seeds eval.seed ..
  steps: 1000  # LunarLander-v3's time limit
  survival: false  # success is a return, which model_survival cannot count
  probe_points: 200  # Figure 1: x across the screen (4 actions x 200 rollouts per iteration)
