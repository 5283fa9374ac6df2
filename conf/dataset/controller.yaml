# Offline dataset: transitions of a controller on the environment (gymnasium.make(id)), a share
# epsilon of its actions uniformly random; reset on termination or truncation, as random_policy
# (qmax.data.behaviour). The controller is checked by one call on a reset observation before any run.
name: controller  # the source: transitions collected with a controller
controller: null  # required: builtin:NAME (cartpole builtin:balance, acrobot builtin:swing_up, mountaincar builtin:push) or a TorchScript file as src/export.py writes it
epsilon: 0.0  # share of steps with a uniformly random action instead of the controller's
random_part: 0.0  # the first share of the transitions from the uniformly random policy, then a reset and the controller (the mixed regime: 0.5)
size: 20000  # number of transitions
seed: 0  # dataset seed, fixed across run seeds (resets, random actions and the epsilon coin)
cache_dir: ${project_root:}/data/cache  # where the collected dataset is cached (checked by metadata and checksum)
