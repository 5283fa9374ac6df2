# The environment's true equations (e.g. Gymnasium CartPole-v1) as the rollout model M and reward R.
# (Named `equations`, not `true`: Hydra reads `dynamics=true` as a boolean.)
name: equations  # which transition model the rollouts use
