# @package _global_
# Tiny settings: a run finishes in seconds (tests, a first look). Not a result.
iterations: 3  # a handful of iterations
dataset:
  size: 1000  # transitions
rollout:
  horizon: 30  # short rollouts
eval:
  episodes: 20  # few evaluation episodes
  steps: 200  # short episodes
  probe_points: 101  # a coarse Figure 1 probe
fit:
  patience: 5  # stop early quickly
  max_epochs: 20  # and never run long
