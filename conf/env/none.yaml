# @package _global_
# No environment: a user's dataset (dataset=file or dataset=minari) defines the states and
# actions, and there are no equations: it needs dynamics=learned with a learned reward and a
# learned termination (set here), and no simulator evaluation (eval=none, set here).
env:
  name: none  # the data's own dimensions (qmax.envs.logged)
dynamics:
  reward: learned  # no reward formula to name
  termination: learned  # no termination bounds to name
eval:
  simulator: false  # nothing to simulate
  steps: 500  # model_survival's horizon (set it to your task's episode length)
