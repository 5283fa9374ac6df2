# @package _global_
# Cart-pole (Gymnasium CartPole-v1 equations, the paper's shaped reward): the paper's experiment.
# Its horizon, evaluation length and probe are the groups' defaults (rollout/, eval/).
env:
  name: cartpole  # qmax.envs.ENVS key
